"""`radfoam ingest`: a folder of photos or a video -> a COLMAP dataset (SfM, pycolmap)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from radfoam_cl.data.ingest import CAMERA_MODELS, MATCHERS
from radfoam_cl.data.ingest import ingest as run_ingest

from .common import user_errors


@click.command()
@click.argument("photos", type=click.Path(path_type=Path))
@click.option(
    "--out",
    "out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Dataset folder to create (must not exist): images/, sparse/0, images_{2,4,8}/.",
)
@click.option(
    "--matcher",
    type=click.Choice(MATCHERS),
    help="exhaustive (the default for photos) or sequential (the default for a video).",
)
@click.option(
    "--fps",
    type=click.FloatRange(min=0, min_open=True),
    help="A video: keep the sharpest frame of every 1/FPS seconds (default 2).",
)
@click.option(
    "--frames",
    type=click.IntRange(min=2),
    help="A video: keep N frames, the sharpest of N equal stretches of it.",
)
@click.option(
    "--camera-model",
    type=click.Choice(
        CAMERA_MODELS,
        case_sensitive=False,
    ),
    default="SIMPLE_RADIAL",
    show_default=True,
    help="COLMAP camera model to estimate (distorted models are traced exactly).",
)
@click.option(
    "--per-image-camera",
    is_flag=True,
    help="Estimate intrinsics per image (default: one camera shared by all photos).",
)
@click.option(
    "--sift-threshold",
    type=click.FloatRange(min=0, min_open=True),
    default=0.0067,
    show_default=True,
    help="SIFT peak threshold; lower finds more features on weak texture.",
)
@click.option("--colmap-log", is_flag=True, help="Show COLMAP's own log (verbose).")
@click.option("--quiet", is_flag=True, help="No progress output.")
def ingest(
    photos,
    out,
    matcher,
    fps,
    frames,
    camera_model,
    per_image_camera,
    sift_threshold,
    colmap_log,
    quiet,
):
    """Run structure from motion on the photos in PHOTOS (a folder, or a video file:
    .mp4, .mov, ...) and write a COLMAP dataset that `radfoam train` reads.

    From a video, evenly spread frames are kept (--fps or --frames; the sharpest of
    each stretch of time), decoded by PyAV's bundled FFmpeg.

    \b
    Example:
      radfoam ingest my_photos/ --out data/garden
      radfoam ingest walkaround.mp4 --out data/walk --frames 120
      radfoam train data/garden --out runs/garden --downsample 4"""
    from radfoam_cl.data.video import is_video

    if fps is not None and frames is not None:
        raise click.UsageError("give --fps or --frames, not both")
    if matcher is None:
        matcher = "sequential" if is_video(photos) else "exhaustive"
    t0 = time.perf_counter()

    def stage(message):
        if not quiet:
            click.echo(f"[{time.perf_counter() - t0:6.1f} s] {message} ...", err=True)

    with user_errors():
        result = run_ingest(
            photos,
            out,
            matcher=matcher,
            camera_model=camera_model.upper(),
            single_camera=not per_image_camera,
            peak_threshold=sift_threshold,
            stage=stage,
            progress=not quiet,
            colmap_log=colmap_log,
            fps=fps,
            frames=frames,
        )
    click.echo(
        f"registered {result.n_registered} of {result.n_photos} images, "
        f"{result.n_points} SfM points; dataset in {result.root} "
        f"({time.perf_counter() - t0:.0f} s)"
    )
    warning = result.registration_warning()
    if warning:
        click.echo(warning, err=True)
