"""The `radfoam` console script. Tiny on purpose: a Ctrl-C while the command's
modules (numpy, pyopencl, ...) are still importing ends quietly too."""

from __future__ import annotations

import sys

from .status import EXIT_INTERRUPTED


def main():
    try:
        from .main import cli

        cli(prog_name="radfoam")
    except KeyboardInterrupt:
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
