"""`radfoam demo`: the whole pipeline on the built-in scene: generate, train,
evaluate, render an orbit."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from .common import EXIT_INTERRUPTED, user_errors
from .options import quiet_option

DEMO_ITERATIONS = 4000


@click.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("demo_out"),
    show_default=True,
    help="Folder for the scene, the run and the renders.",
)
@click.option(
    "--iterations", type=click.IntRange(min=1), default=DEMO_ITERATIONS, show_default=True
)
@click.option(
    "--size",
    type=click.IntRange(min=16),
    default=64,
    show_default=True,
    help="Image width and height of the built-in scene.",
)
@click.option(
    "--views",
    type=click.IntRange(min=2),
    default=150,
    show_default=True,
    help="Training views (plus 8 test views); with few views the foam overfits.",
)
@quiet_option
def demo(out_dir: Path, iterations: int, size: int, views: int, quiet: bool):
    """Generate the built-in scene, train a foam on it, print its test PSNR, and render
    an orbit of novel views to OUT/orbit, the same with a mirror and a glass sphere
    inserted to OUT/mirror, and a 360-degree panorama to OUT/panorama."""
    from radfoam_cl.config import TrainConfig
    from radfoam_cl.data.synthetic import INSERTED_OBJECTS, SceneSpec, write_scene
    from radfoam_cl.run import evaluate_run, render_run, train_run

    with user_errors():
        t0 = time.perf_counter()
        scene = out_dir / f"scene_{size}"
        if not scene.exists():
            click.echo(f"rendering the built-in scene ({views} + 8 views, {size}x{size}) ...")
            write_scene(scene, SceneSpec(n_train=views, n_test=8, width=size, height=size))
        run = out_dir / "run"
        if run.exists():  # the demo's own folder: each demo trains afresh
            import shutil

            shutil.rmtree(run)
        # The budget the demo was tuned with, not one derived from the data by a preset.
        defaults = TrainConfig()
        values = {
            "iterations": iterations,
            "seed": 0,
            "target_points": defaults.target_points,
            "init_points": defaults.init_points,
        }
        outcome = train_run(scene, run, values, progress=not quiet)
        if outcome.stopped_by:
            click.echo(f"{outcome.stopped_by}: the demo stopped", err=True)
            raise SystemExit(EXIT_INTERRUPTED)
        result = evaluate_run(run, None, "test", progress=not quiet)
        paths = render_run(run, out_dir / "orbit", orbit=8, overwrite=True)
        # What a ray tracer adds: a mirror and a glass sphere inserted, and a panorama.
        objects = out_dir / "objects.json"
        objects.write_text(json.dumps(INSERTED_OBJECTS, indent=1))
        render_run(run, out_dir / "mirror", orbit=8, overwrite=True, insert=objects)
        panorama_size = (4 * size, 2 * size)
        render_run(run, out_dir / "panorama", orbit=1, overwrite=True, camera_model="equirect",
                   size=panorama_size, insert=objects)  # fmt: skip
        click.echo(
            f"test PSNR {result['psnr']:.2f} dB, SSIM {result['ssim']:.4f} over "
            f"{result['n_images']} novel views; {result['fps']:.1f} FPS; "
            f"{len(paths)} orbit images in {out_dir / 'orbit'}/, with a mirror and a glass "
            f"sphere inserted in {out_dir / 'mirror'}/, a 360 panorama in "
            f"{out_dir / 'panorama'}/; total {time.perf_counter() - t0:.0f} s"
        )
