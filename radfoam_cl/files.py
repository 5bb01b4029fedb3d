"""Small helpers for the files this package writes."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def umask_permissions(path) -> None:
    """Give a file made by tempfile.mkstemp (always 0600) the permissions open() would
    have given it, so renamed-into-place outputs are as readable as any other file."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


@contextlib.contextmanager
def atomic_path(path, prefix: str | None = None, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path`` (named ``prefix``...``suffix``, default
    ``.NAME.``...``.tmp``) to write; when the block succeeds it gets open()'s permissions
    and is renamed over ``path`` (a reader sees the old file or the new one, never half
    of one); when it fails it is removed."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(
        prefix=prefix if prefix is not None else f".{path.name}.", suffix=suffix, dir=path.parent
    )
    os.close(fd)
    try:
        yield tmp
        umask_permissions(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
