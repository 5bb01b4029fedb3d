"""Small helpers for the files this package writes."""

from __future__ import annotations

import os


def umask_permissions(path) -> None:
    """Give a file made by tempfile.mkstemp (always 0600) the permissions open() would
    have given it, so renamed-into-place outputs are as readable as any other file."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)
