"""`radfoam eval`: image metrics of a trained run on a dataset split."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from .common import user_errors


@click.command("eval")
@click.argument("run", type=click.Path(path_type=Path))
@click.option(
    "--data",
    type=click.Path(path_type=Path),
    help="Dataset folder (default: the one the run was trained on).",
)
@click.option(
    "--split", default="test", show_default=True, type=click.Choice(["train", "val", "test"])
)
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
def eval_command(run, data, split, as_json):
    """Render every image of a split and report PSNR, SSIM and rendering FPS.

    SSIM is the 3DGS definition (full map, zero padding); ssim_skimage is
    skimage.metrics.structural_similarity with the same window (5 px border cropped)."""
    with user_errors():
        result = evaluate_run(run, data, split, progress=not as_json)
    if as_json:
        click.echo(json.dumps(result))
        return
    for image in result["per_image"]:
        click.echo(
            f"{image['name']:>24s}  PSNR {image['psnr']:6.2f}  SSIM {image['ssim']:.4f}"
            f"  SSIM(skimage) {image['ssim_skimage']:.4f}"
        )
    click.echo(
        f"mean over {result['n_images']} {split} images: PSNR {result['psnr']:.2f} dB, "
        f"SSIM {result['ssim']:.4f} (3DGS), {result['ssim_skimage']:.4f} (skimage); "
        f"{result['fps']:.1f} FPS on {result['device']}"
    )


def evaluate_run(run: Path, data: Path | None, split: str, progress: bool = False) -> dict:
    from radfoam_cl import get_device
    from radfoam_cl.checkpoint import load_foam
    from radfoam_cl.data.dataset import load_dataset
    from radfoam_cl.evaluate import evaluate
    from radfoam_cl.run import checkpoint_path, data_path
    from radfoam_cl.train import TrainConfig

    foam, meta = load_foam(checkpoint_path(run))
    config = TrainConfig.from_dict(json.loads(meta["config"]))
    dataset = load_dataset(
        data_path(run, data), split, config.background, meta["normalization"], config.downsample
    )
    device = get_device()
    with click.progressbar(
        length=len(dataset),
        label=f"evaluating {split}",
        hidden=not progress,
        file=sys.stderr,
    ) as bar:
        result = evaluate(foam, dataset, device, progress=lambda done, total: bar.update(1))
    result["split"] = split
    return result
