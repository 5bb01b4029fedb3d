"""Shared pieces of the commands: turning library errors into one-line messages, and
the exit status of an interrupted command."""

from __future__ import annotations

import contextlib

import click

from radfoam_cl.device import DeviceError, KernelBuildError

from .status import EXIT_INTERRUPTED, INTERRUPTED_MESSAGE


@contextlib.contextmanager
def user_errors():
    """Errors a user can cause or fix become one line and exit status 1."""
    try:
        yield
    except (DeviceError, ValueError, OSError, FloatingPointError) as exc:
        raise click.ClickException(str(exc)) from exc
    except KernelBuildError as exc:
        raise click.ClickException(f"kernel build failed (please report): {exc}") from exc


class Group(click.Group):
    """The command group; Ctrl-C anywhere (start-up included) ends quietly with 130."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            click.echo(INTERRUPTED_MESSAGE, err=True)
            raise click.exceptions.Exit(EXIT_INTERRUPTED) from None
