"""`radfoam view`: a browser viewer of a trained run (viser)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from .common import user_errors
from .options import data_option


@click.command()
@click.argument("run", type=click.Path(path_type=Path))
@data_option
@click.option("--port", type=click.IntRange(0, 65535), default=8080, show_default=True,
              help="Port to serve on (0: any free one).")  # fmt: skip
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to bind: 127.0.0.1 serves this machine only; 0.0.0.0 every network "
    "(the viewer has no login).",
)
@click.option(
    "--insert",
    type=click.Path(dir_okay=False, path_type=Path),
    help="JSON file of objects to insert (as `radfoam render --insert`); the page toggles them.",
)
def view(run, data, port, host, insert):
    """Serve RUN to a web browser: drag to orbit, scroll to zoom; the page shows FPS and
    the point count, jumps to training views and toggles depth. Ctrl-C stops it.

    The images are rendered here by the OpenCL tracer (reduced resolution while the
    camera moves, full once it rests) and sent to the page."""
    from radfoam_cl.viewer import ViewerConfig

    with user_errors():
        from radfoam_cl.run import view_run

        viewer = view_run(run, data, ViewerConfig(host=host, port=port), insert)
    click.echo(f"viewing {run} at {viewer.url} (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        click.echo("stopping the viewer", err=True)
    finally:
        viewer.stop()
