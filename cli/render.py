"""`radfoam render`: images (and depth) of a trained run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from .common import user_errors


@click.command()
@click.argument("run", type=click.Path(path_type=Path))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for the images.",
)
@click.option(
    "--data",
    type=click.Path(path_type=Path),
    help="Dataset folder (default: the one the run was trained on).",
)
@click.option(
    "--split", type=click.Choice(["train", "val", "test"]), help="Render the cameras of this split."
)
@click.option(
    "--orbit",
    type=click.IntRange(min=1),
    help="Render N views on a circle around the scene instead.",
)
@click.option("--depth", is_flag=True, help="Also write depth (dataset units) as EXR.")
def render_command(run, out_dir, data, split, orbit, depth):
    """Render a split's cameras (--split) or an orbit (--orbit N) to PNG images."""
    if (split is None) == (orbit is None):
        raise click.UsageError("give exactly one of --split or --orbit")
    with user_errors():
        paths = render_run(run, out_dir, data, split, orbit, depth)
    click.echo(f"wrote {len(paths)} image(s) to {out_dir}/")


def orbit_cameras(cameras, n_views: int):
    """N cameras on a circle around the training cameras' focus point (where their
    optical axes meet), at their mean distance and height, with the first camera's
    intrinsics."""
    import numpy as np

    from radfoam_cl.camera import Camera, look_at
    from radfoam_cl.train import focus_point

    focus, _ = focus_point(cameras)
    # The scene's up: opposite the mean image-down axis of the training cameras.
    up = -np.mean([c.c2w[:3, 1] for c in cameras], axis=0)
    up /= np.linalg.norm(up)
    offsets = np.array([c.centre for c in cameras]) - focus
    height = float((offsets @ up).mean())
    radius = float(np.linalg.norm(offsets - np.outer(offsets @ up, up), axis=1).mean())
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    first = cameras[0]
    out = []
    for angle in np.linspace(0.0, 2.0 * np.pi, n_views, endpoint=False):
        eye = focus + radius * (np.cos(angle) * e1 + np.sin(angle) * e2) + height * up
        out.append(
            Camera.pinhole(
                first.width,
                first.height,
                first.fx,
                first.fy,
                first.cx,
                first.cy,
                look_at(eye, focus, up),
            )
        )
    return out


def render_run(run: Path, out_dir: Path, data, split, orbit, depth) -> list[Path]:
    from radfoam_cl import get_device, render
    from radfoam_cl.checkpoint import load_foam
    from radfoam_cl.data.dataset import load_dataset
    from radfoam_cl.data.images import write_image
    from radfoam_cl.run import checkpoint_path, data_path
    from radfoam_cl.train import TrainConfig

    foam, meta = load_foam(checkpoint_path(run))
    config = TrainConfig.from_dict(json.loads(meta["config"]))
    normalization = meta["normalization"]
    dataset = load_dataset(
        data_path(run, data), split or "train", config.background, normalization, config.downsample
    )
    if orbit:
        cameras = orbit_cameras(dataset.cameras, orbit)
        names = [f"orbit_{i:03d}" for i in range(orbit)]
    else:
        cameras = dataset.cameras
        names = [Path(n).stem for n in dataset.image_names]
    device = get_device()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    with click.progressbar(
        list(zip(cameras, names, strict=True)),
        label="rendering",
        file=sys.stderr,
    ) as bar:
        for camera, name in bar:
            image = render(foam, camera, device=device)
            path = out_dir / f"{name}.png"
            write_image(path, image.rgb)
            paths.append(path)
            if depth:
                write_image(out_dir / f"{name}_depth.exr", image.depth / normalization.scale)
    return paths
