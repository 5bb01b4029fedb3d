"""`radfoam export`: a run's foam in formats other tools read."""

from __future__ import annotations

from pathlib import Path

import click

from radfoam_cl.fields import OFFICIAL_FIELD

from .common import user_errors


@click.command()
@click.argument("run", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["radfoam-ply", "points"]),
    default="radfoam-ply",
    show_default=True,
    help="radfoam-ply: the official Radiant Foam scene.ply (its viewer and ports read "
    "it); points: a plain coloured point cloud (MeshLab, CloudCompare).",
)
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
def export(run, out, fmt, overwrite):
    """Write the foam of RUN to OUT (PLY), in the dataset's world frame.

    radfoam-ply is the official layout (points, uint8 colour, activated density, SH
    coefficients, Delaunay adjacency) plus the DC colour as floats (the uint8 colour
    alone washes colours out) and header comments that let `radfoam import-ply`
    restore the run. The official viewer renders every scene as Voronoi cells: a run
    of the tet field looks blockier there than in `radfoam render`."""
    with user_errors():
        from radfoam_cl.checkpoint import read_attribute
        from radfoam_cl.run import checkpoint_path, export_run

        path = export_run(run, out, fmt, overwrite)
        field = read_attribute(checkpoint_path(run), "field")
    click.echo(f"wrote {path} ({fmt})")
    if fmt == "radfoam-ply" and str(field) != OFFICIAL_FIELD:
        click.echo(
            f"note: this run's field is {field}; the official viewer shows the same points "
            f"as its own ({OFFICIAL_FIELD}) field",
            err=True,
        )
