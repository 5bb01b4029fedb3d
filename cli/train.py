"""`radfoam train`: fit a foam to a dataset's training images."""

from __future__ import annotations

from pathlib import Path

import click

from .common import user_errors


@click.command()
@click.argument("data", type=click.Path(path_type=Path))
@click.option(
    "--out",
    "run",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Run folder: checkpoint.h5, config.json, log.jsonl.",
)
@click.option("--iterations", type=click.IntRange(min=1), help="Total iterations.")
@click.option("--seed", type=int, help="Random seed (runs are reproducible per device).")
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=Path),
    help="JSON file of TrainConfig options.",
)
@click.option(
    "--points",
    "init_points",
    type=click.IntRange(min=1),
    help="Initial points: SfM points sampled when the dataset has them, else random.",
)
@click.option(
    "--target-points",
    type=click.IntRange(min=1),
    help="Inner point count that densification grows to.",
)
@click.option("--sh-degree", type=click.IntRange(0, 3))
@click.option(
    "--field",
    type=click.Choice(["tet", "voronoi"]),
    help="tet: values interpolated linearly in the Delaunay tets (the default); voronoi: "
    "constant per Voronoi cell (the published Radiant Foam model). Stored in the run; "
    "eval and render follow it.",
)
@click.option(
    "--preset",
    type=click.Choice(["quick", "default", "high"]),
    default="default",
    show_default=True,
    help="Training budget derived from the data: iterations = epochs x training pixels "
    "/ crop pixels (quick 3, default 8, high 20 epochs), target points = training pixels "
    "/ 200, 100 or 40. --config and the options above override it.",
)
@click.option(
    "--downsample",
    type=click.Choice(["1", "2", "4", "8"]),
    help="COLMAP data: train on images at 1/K resolution (images_K/, built when missing).",
)
@click.option("--no-densify", is_flag=True, help="Keep the point count fixed.")
@click.option("--resume", is_flag=True, help="Continue from RUN/checkpoint.h5.")
@click.option(
    "--stop-after",
    type=click.IntRange(min=1),
    help="Save and stop at this iteration (resume later with --resume).",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def train(
    data,
    run,
    iterations,
    seed,
    config_file,
    init_points,
    target_points,
    sh_degree,
    field,
    preset,
    downsample,
    no_densify,
    resume,
    stop_after,
    quiet,
):
    """Train a foam on DATA (a NeRF-synthetic or COLMAP folder) into the run folder RUN.

    Example: radfoam train scene/ --out runs/scene --iterations 3000"""
    with user_errors():
        from radfoam_cl.train import load_config_values

        overrides = {
            "iterations": iterations,
            "seed": seed,
            "init_points": init_points,
            "target_points": target_points,
            "sh_degree": sh_degree,
            "field": field,
            "downsample": int(downsample) if downsample else None,
            "densify": False if no_densify else None,
        }
        values = load_config_values(config_file, overrides)
        run_training(data, run, values, resume, stop_after, quiet, overrides, preset)


def run_training(
    data: Path,
    run: Path,
    values: dict,
    resume: bool,
    stop_after,
    quiet: bool,
    overrides: dict | None = None,
    preset: str = "default",
) -> dict:
    """The train command's work (also used by the demo): returns the last log record.
    ``values``: TrainConfig values to put on top of the preset's for this dataset
    (a resumed run keeps its stored config)."""
    import dataclasses
    import json

    from radfoam_cl import get_device
    from radfoam_cl.checkpoint import load_train_state, save_checkpoint
    from radfoam_cl.data.dataset import load_dataset
    from radfoam_cl.run import checkpoint_path, write_json_atomic
    from radfoam_cl.train import TrainConfig, Trainer

    device = get_device()
    state = None
    if resume:
        state, stored, normalization = load_train_state(checkpoint_path(run), device)
        extend_to = (overrides or {}).get("iterations")  # the only option a resume changes
        config = dataclasses.replace(stored, iterations=extend_to) if extend_to else stored
        dataset = load_dataset(
            data, "train", config.background, normalization, config.downsample, not quiet
        )
    else:
        if (run / "checkpoint.h5").exists():
            raise click.ClickException(
                f"{run} already holds a run: use --resume to continue it, or choose another --out"
            )
        from radfoam_cl.presets import config_for_dataset

        downsample = values.get("downsample", TrainConfig.downsample)
        background = values.get("background", TrainConfig.background)
        dataset = load_dataset(data, "train", background, None, downsample, not quiet)
        config = config_for_dataset(dataset, preset, values)
    run.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run / "config.json", json.loads(config.to_json()))
    write_json_atomic(run / "run.json", {"data": str(Path(data).resolve())})
    click.echo(f"device: {device.name}", err=True)
    click.echo(
        f"{len(dataset)} training images of {dataset.cameras[0].width}x"
        f"{dataset.cameras[0].height} from {data}",
        err=True,
    )
    trainer = Trainer(config, dataset, device, state)
    log_file = (run / "log.jsonl").open("a")

    def on_check(record):
        log_file.write(json.dumps(record) + "\n")
        log_file.flush()

    def on_checkpoint(train_state):
        save_checkpoint(run / "checkpoint.h5", train_state, config, dataset.normalization)

    try:
        trainer.train(
            until=stop_after, progress=not quiet, on_check=on_check, on_checkpoint=on_checkpoint
        )
    finally:
        log_file.close()
    state = trainer.state
    save_checkpoint(run / "checkpoint.h5", state, config, dataset.normalization)
    last = state.log[-1] if state.log else {}
    click.echo(
        f"iteration {state.iteration}/{config.iterations}: training PSNR "
        f"{last.get('psnr', float('nan')):.2f} dB, {state.foam.n_points} points, "
        f"{trainer.timings['train_seconds']:.0f} s; checkpoint {run / 'checkpoint.h5'}"
    )
    return last
