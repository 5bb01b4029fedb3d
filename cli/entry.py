"""The `radfoam` console script. Tiny on purpose: a Ctrl-C while the command's
modules (numpy, pyopencl, ...) are still importing ends quietly too."""

from __future__ import annotations

import os
import signal
import sys

from .status import EXIT_INTERRUPTED


def interrupt(signum, frame):
    """SIGINT's handler for the whole process. Outside imports it raises
    KeyboardInterrupt as Python's own does (the commands turn it into a quiet 130, and
    training into a checkpoint). Inside an import it ends the process at once: a C
    extension that is importing (numpy's) turns a KeyboardInterrupt raised under it
    into an ImportError with a traceback, and an import writes nothing to clean up."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            os.write(sys.stderr.fileno(), b"interrupted\n")
            os._exit(EXIT_INTERRUPTED)
        frame = frame.f_back
    raise KeyboardInterrupt


def main():
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not ignored
        signal.signal(signal.SIGINT, interrupt)
    try:
        from .main import cli

        cli(prog_name="radfoam")
    except KeyboardInterrupt:
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
