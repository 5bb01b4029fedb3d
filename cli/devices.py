"""`radfoam devices`: list OpenCL platforms and devices, and which would be used."""

from __future__ import annotations

import os

import click

from .common import user_errors


@click.command()
def devices():
    """List OpenCL devices and mark the one radfoam would use, and why."""
    from radfoam_cl.device import ENV_VAR, DeviceError, choose_device, list_devices

    with user_errors():
        infos = list_devices()
    choice, problem = None, None
    try:
        choice = choose_device()
    except DeviceError as exc:
        problem = str(exc)
    for info in infos:
        mark = "*" if choice is not None and info == choice.info else " "
        click.echo(
            f"{mark} {info.label}  {info.device_type:<4} {info.device_name}  "
            f"[{info.platform_name}, {info.platform_version}]"
        )
    if choice is not None:
        click.echo(f"\n* = chosen: {choice.reason}")
    click.echo(f"Choose with {ENV_VAR}=P:D (index above) or a name substring, e.g. {ENV_VAR}=pocl")
    if problem is not None:
        setting = os.environ.get(ENV_VAR)
        raise click.ClickException(
            f"{ENV_VAR}={setting} matches none of the devices listed above"
            if setting and infos
            else problem
        )
