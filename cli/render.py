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
@click.option(
    "--camera",
    "camera_model",
    type=click.Choice(["pinhole", "fisheye", "equirect", "orthographic"]),
    default="pinhole",
    show_default=True,
    help="From the same poses: pinhole (the cameras as they are, distortion included), "
    "fisheye (equidistant, --fov across the width), equirect (360 x 180 degree "
    "panorama, 2:1) or orthographic (parallel rays, --extent across).",
)
@click.option(
    "--fov",
    type=click.FloatRange(0, 360, min_open=True),
    default=180.0,
    show_default=True,
    help="Fisheye field of view across the image width, degrees.",
)
@click.option(
    "--size",
    type=(click.IntRange(min=1), click.IntRange(min=1)),
    help="Image width and height (default: the camera's; equirect: 2H x H).",
)
@click.option(
    "--extent",
    type=click.FloatRange(min=0, min_open=True),
    help="Orthographic: the image width in dataset units (default: what the camera "
    "sees at the scene's focus point).",
)
@click.option(
    "--insert",
    type=click.Path(dir_okay=False, path_type=Path),
    help="JSON file of mirrors, glass and opaque spheres / planes to insert, in the "
    "dataset's coordinates (README: Inserted objects).",
)
@click.option(
    "--max-bounces",
    type=click.IntRange(0, 15),
    default=8,
    show_default=True,
    help="Surfaces a ray may meet (with --insert).",
)
@samples_option
@quiet_option
def render_command(
    run, out_dir, data, split, orbit, depth, overwrite, camera_model, fov, size, extent,
    insert, max_bounces, samples, quiet,
):  # fmt: skip
    """Render a split's cameras (--split) or an orbit (--orbit N) to PNG images.

    Depth (--depth) is the expected termination distance along each pixel's ray from
    its origin, in dataset units. Existing files in OUT are never replaced unless
    --overwrite is given.

    \b
    Example:
      radfoam render runs/scene --orbit 8 --camera fisheye --fov 190 --out fisheye/"""
    if (split is None) == (orbit is None):
        raise click.UsageError("give exactly one of --split or --orbit")
    if samples > 1 and camera_model != "pinhole":
        raise click.UsageError("--samples above 1 needs --camera pinhole")
    with user_errors():
        from radfoam_cl.run import render_run

        paths = render_run(
            run, out_dir, data, split, orbit, depth, overwrite, not quiet, samples=samples,
            camera_model=camera_model, fov=fov, size=size, extent=extent, insert=insert,
            max_bounces=max_bounces,
        )  # fmt: skip
    click.echo(f"wrote {len(paths)} image(s) to {out_dir}/")
