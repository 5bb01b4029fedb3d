"""`radfoam import-ply`: a run made from a scene.ply (the official code's, or ours)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import user_errors


@click.command("import-ply")
@click.argument("ply", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--out", "run", type=click.Path(file_okay=False, path_type=Path), required=True,
    help="The run folder to create.",
)  # fmt: skip
@click.option(
    "--data",
    type=click.Path(path_type=Path),
    required=True,
    help="The dataset the scene belongs to: eval and render use its cameras.",
)
@click.option(
    "--downsample",
    type=click.Choice(["1", "2", "4", "8"]),
    default="1",
    show_default=True,
    help="COLMAP datasets: evaluate on images_K/ (the resolution the scene was trained at).",
)
def import_ply(ply, run, data, downsample):
    """Make a run from PLY that `radfoam eval`, `render` and `export` accept.

    A file written by `radfoam export` restores its run's field, SH degree and frame;
    any other scene.ply (the official code's) is read as the published model — the
    Voronoi field — in the dataset's world frame, its colour from color_sh_* and the
    uint8 DC colour. An imported run cannot be resumed (it has no optimizer state)."""
    with user_errors():
        from radfoam_cl.run import import_run

        info = import_run(ply, run, data, int(downsample), report=lambda m: click.echo(m, err=True))
    click.echo(
        f"imported {info['points']} points ({info['field']} field, SH degree "
        f"{info['sh_degree']}) into {info['checkpoint']}; try: radfoam eval {run}"
    )
