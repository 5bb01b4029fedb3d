"""`radfoam`: the command group. Each command lives in its own module."""

from __future__ import annotations

import click

from radfoam_cl import __version__

from .common import Group
from .demo import demo
from .devices import devices
from .eval import eval_command
from .export import export
from .import_ply import import_ply
from .ingest import ingest
from .render import render_command
from .train import train
from .view import view


@click.group(cls=Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="radfoam")
def cli():
    """radfoam_cl: differentiable volumetric ray tracing of Delaunay foams in OpenCL.

    The OpenCL device is chosen automatically (a GPU if there is one, else the CPU);
    set RADFOAM_CL_DEVICE to a platform:device index or a name substring (`pocl`,
    `gpu`, `nvidia` ...) to pick one. `radfoam devices` lists them."""


cli.add_command(devices)
cli.add_command(ingest)
cli.add_command(train)
cli.add_command(eval_command)
cli.add_command(render_command, name="render")
cli.add_command(view)
cli.add_command(export)
cli.add_command(import_ply)
cli.add_command(demo)


if __name__ == "__main__":  # `python -m radfoam_cl.cli.entry` also guards imports
    cli()
