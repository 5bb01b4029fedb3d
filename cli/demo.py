"""`radfoam demo`: render a built-in foam from a few cameras and report throughput."""

from __future__ import annotations

import time
from pathlib import Path

import click

from .common import user_errors


@click.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("demo_out"),
    show_default=True,
    help="Folder for the PNG images.",
)
@click.option(
    "--points",
    "n_points",
    type=click.IntRange(min=100),
    default=50_000,
    show_default=True,
    help="Points in the built-in foam.",
)
@click.option("--views", type=click.IntRange(min=1), default=6, show_default=True)
@click.option(
    "--size",
    type=click.IntRange(min=8),
    default=256,
    show_default=True,
    help="Image width and height in pixels.",
)
def demo(out_dir: Path, n_points: int, views: int, size: int):
    """Render a built-in procedural foam from an orbit of cameras to PNGs.

    Prints the device and the rendering throughput (rays/s and tet-steps/s)."""
    import numpy as np

    from radfoam_cl import get_device, render
    from radfoam_cl.data.images import write_image
    from radfoam_cl.scenes import blob_foam, orbit_cameras

    with user_errors():
        device = get_device()
        click.echo(f"device: {device.name}  ({device.choice.reason})")
        t0 = time.perf_counter()
        foam = blob_foam(n_points, seed=0, sh_degree=1)
        click.echo(f"built {foam} in {time.perf_counter() - t0:.1f} s")
        out_dir.mkdir(parents=True, exist_ok=True)
        cameras = orbit_cameras(views, radius=2.8, width=size, height=size)
        render(foam, cameras[0], device=device)  # compile and warm up
        total_rays = total_steps = 0
        total_seconds = 0.0
        with click.progressbar(list(enumerate(cameras)), label="rendering") as bar:
            for index, camera in bar:
                image = render(foam, camera, background=(1.0, 1.0, 1.0), device=device)
                total_seconds += image.total_seconds
                total_rays += camera.n_pixels
                total_steps += int(image.steps.sum())
                write_image(out_dir / f"view_{index:03d}.png", image.rgb)
        click.echo(f"{views} images of {size}x{size} in {out_dir}/")
        click.echo(
            f"throughput: {total_rays / total_seconds / 1e6:.2f} M rays/s, "
            f"{total_steps / total_seconds / 1e6:.1f} M tet-steps/s "
            f"({np.mean(total_steps / total_rays):.0f} steps per ray)"
        )
