"""The `radfoam` console script. Tiny on purpose: a Ctrl-C while the command's
modules (numpy, pyopencl, ...) are still importing ends quietly too."""

from __future__ import annotations

import contextlib
import os
import signal
import sys

from .status import EXIT_INTERRUPTED, INTERRUPTED_MESSAGE


def interrupt(signum, frame):
    """SIGINT's handler for the whole process. While a module loads (importlib's
    _find_and_load is on the stack: the first import of a module, which in these
    commands happens while they start) it ends the process at once with 130, since a
    C extension that is importing (numpy's) turns a KeyboardInterrupt raised under it
    into an ImportError with a traceback. Everywhere else it raises KeyboardInterrupt
    as Python's own handler does: the commands clean up and exit 130 quietly (training
    installs its own handler, which saves a checkpoint)."""
    while frame is not None:
        code = frame.f_code
        if code.co_name == "_find_and_load" and code.co_filename.startswith("<frozen importlib"):
            with contextlib.suppress(OSError):  # (no stderr to tell)
                os.write(2, f"{INTERRUPTED_MESSAGE}\n".encode())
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
