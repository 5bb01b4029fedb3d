"""`radfoam train`: fit a foam to a dataset's training images."""

from __future__ import annotations

from pathlib import Path

import click

from radfoam_cl.fields import FIELD_NAMES

from .common import EXIT_INTERRUPTED, user_errors
from .options import given_on_command_line, quiet_option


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
    type=click.Choice(list(FIELD_NAMES)),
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
    "/ crop pixels (quick 3, default 16, high 48 epochs), target points = training pixels "
    "/ 100, 100 or 40. --config and the options above override it.",
)
@click.option(
    "--downsample",
    type=click.Choice(["1", "2", "4", "8"]),
    help="COLMAP data: train on images at 1/K resolution (images_K/, built when missing).",
)
@click.option("--no-densify", is_flag=True, help="Keep the point count fixed.")
@click.option(
    "--triangulate",
    is_flag=True,
    help="A dataset with poses but no SfM points (NeRF-synthetic): start from points "
    "triangulated from SIFT matches between the training views with their poses, as "
    "from SfM points (about a minute for 80 views of 200x200; pinhole cameras).",
)
@click.option(
    "--no-stereo",
    is_flag=True,
    help="A dataset with poses but no SfM points: start from random points instead of "
    "plane-sweep stereo points (the default: surface points from the training views "
    "and their poses, about 20 s for 80 views of 200x200; pinhole cameras).",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue from RUN/checkpoint.h5 with its stored config (only --iterations, to "
    "extend it, --stop-after and --quiet apply).",
)
@click.option(
    "--force",
    is_flag=True,
    help="With --resume: continue even if DATA differs from the run's dataset.",
)
@click.option(
    "--stop-after",
    type=click.IntRange(min=1),
    help="Save and stop at this iteration (resume later with --resume).",
)
@quiet_option
@click.pass_context
def train(
    ctx,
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
    triangulate,
    no_stereo,
    resume,
    force,
    stop_after,
    quiet,
):
    """Train a foam on DATA (a NeRF-synthetic or COLMAP folder) into the run folder RUN.

    Ctrl-C (or SIGTERM) stops after the current iteration and saves a checkpoint to
    resume from (exit status 130); a second Ctrl-C aborts at once.

    Example: radfoam train scene/ --out runs/scene --iterations 3000"""
    with user_errors():
        from radfoam_cl.config import load_config_values
        from radfoam_cl.run import train_run

        if resume:
            ignored = given_on_command_line(ctx, RESUME_IGNORES)
            if ignored:
                raise click.UsageError(
                    f"{', '.join(ignored)} cannot change a resumed run (it keeps its stored "
                    "config): drop them, or train a new run"
                )
        elif force:
            raise click.UsageError("--force applies to --resume only")
        overrides = {
            "seed": seed,
            "init_points": init_points,
            "target_points": target_points,
            "sh_degree": sh_degree,
            "field": field,
            "downsample": int(downsample) if downsample else None,
            "densify": False if no_densify else None,
            "init_triangulate": True if triangulate else None,
            "init_stereo": False if no_stereo else None,
        }
        values = {} if resume else load_config_values(config_file, overrides)
        outcome = train_run(
            data,
            run,
            values,
            preset=preset,
            resume=resume,
            iterations=iterations,
            stop_after=stop_after,
            force=force,
            progress=not quiet,
        )
    state, config, last = outcome.state, outcome.config, outcome.last_record
    if outcome.stopped_by:
        click.echo(
            f"{outcome.stopped_by} at iteration {state.iteration}/{config.iterations}: "
            f"checkpoint saved to {outcome.checkpoint}; resume with: radfoam train {data} "
            f"--out {run} --resume",
            err=True,
        )
        ctx.exit(EXIT_INTERRUPTED)
    psnr = f"training PSNR {last['psnr']:.2f} dB, " if "psnr" in last else ""
    click.echo(
        f"iteration {state.iteration}/{config.iterations}: {psnr}{state.foam.n_points} "
        f"points, {outcome.seconds:.0f} s; checkpoint {outcome.checkpoint}"
    )
    if outcome.curves:
        click.echo(
            f"curves: {outcome.curves}; `radfoam eval {run}` writes per-image pictures "
            f"to {run / 'eval'}/"
        )


# Options that define a new run; a resumed one keeps its stored values.
RESUME_IGNORES = (
    "seed",
    "config_file",
    "init_points",
    "target_points",
    "sh_degree",
    "field",
    "preset",
    "downsample",
    "no_densify",
    "triangulate",
    "no_stereo",
)
