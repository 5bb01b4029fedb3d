"""Shared pieces of the commands: turning library errors into one-line messages."""

from __future__ import annotations

import contextlib

import click

from radfoam_cl.device import DeviceError, KernelBuildError


@contextlib.contextmanager
def user_errors():
    """Errors a user can cause or fix become one line and exit status 1."""
    try:
        yield
    except (DeviceError, ValueError, OSError, FloatingPointError) as exc:
        raise click.ClickException(str(exc)) from exc
    except KernelBuildError as exc:
        raise click.ClickException(f"kernel build failed (please report): {exc}") from exc
