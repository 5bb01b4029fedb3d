"""`radfoam render`: images (and depth) of a trained run."""

from __future__ import annotations

from pathlib import Path

import click

from .common import user_errors
from .options import data_option, quiet_option, samples_option


@click.command()
@click.argument("run", type=click.Path(path_type=Path))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for the images.",
)
@data_option
@click.option(
    "--split", type=click.Choice(["train", "val", "test"]), help="Render the cameras of this split."
)
@click.option(
    "--orbit",
    type=click.IntRange(min=1),
    help="Render N views on a circle around the scene instead.",
)
@click.option("--depth", is_flag=True, help="Also write depth (dataset units) as EXR.")
@click.option("--overwrite", is_flag=True, help="Replace images that already exist in OUT.")
@samples_option
@quiet_option
def render_command(run, out_dir, data, split, orbit, depth, overwrite, samples, quiet):
    """Render a split's cameras (--split) or an orbit (--orbit N) to PNG images.

    Existing files in OUT are never replaced unless --overwrite is given."""
    if (split is None) == (orbit is None):
        raise click.UsageError("give exactly one of --split or --orbit")
    with user_errors():
        from radfoam_cl.run import render_run

        paths = render_run(
            run, out_dir, data, split, orbit, depth, overwrite, not quiet, samples=samples
        )
    click.echo(f"wrote {len(paths)} image(s) to {out_dir}/")
