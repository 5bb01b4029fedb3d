"""`radfoam devices`: list OpenCL platforms and devices, and which would be used."""

from __future__ import annotations

import click

from .common import user_errors


@click.command()
def devices():
    """List OpenCL devices and mark the one radfoam would use, and why."""
    from radfoam_cl.device import ENV_VAR, choose_device, list_devices

    with user_errors():
        infos = list_devices()
        choice = choose_device()
    for info in infos:
        mark = "*" if info == choice.info else " "
        click.echo(
            f"{mark} {info.label}  {info.device_type:<4} {info.device_name}  "
            f"[{info.platform_name}, {info.platform_version}]"
        )
    click.echo(f"\n* = chosen: {choice.reason}")
    click.echo(f"Choose with {ENV_VAR}=P:D (index above) or a name substring, e.g. {ENV_VAR}=pocl")
