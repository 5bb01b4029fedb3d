"""Click options that several commands share, declared once."""

from __future__ import annotations

from pathlib import Path

import click

data_option = click.option(
    "--data",
    type=click.Path(path_type=Path),
    help="Dataset folder (default: the one the run was trained on).",
)
quiet_option = click.option("--quiet", is_flag=True, help="No progress bars.")
samples_option = click.option(
    "--samples",
    type=click.IntRange(1, 8),
    default=1,
    show_default=True,
    help="Rays per pixel side: each pixel the mean of K x K rays over its area "
    "(anti-aliased, as a photograph integrates its pixels; K^2 times the work). "
    "Pinhole cameras.",
)


USER_SOURCES = (click.core.ParameterSource.COMMANDLINE, click.core.ParameterSource.ENVIRONMENT)


def given_on_command_line(ctx: click.Context, names) -> list[str]:
    """The options among ``names`` that the user actually passed (not defaults), as
    they are spelled on the command line."""
    given = []
    for param in ctx.command.params:
        if param.name in names:
            source = ctx.get_parameter_source(param.name)
            if source in (
                click.core.ParameterSource.COMMANDLINE,
                click.core.ParameterSource.ENVIRONMENT,
            ):
                given.append(param.opts[0])
    return given
