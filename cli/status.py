"""Exit statuses of the `radfoam` commands beyond click's own (0 done, 1 error, 2 usage),
and the line an interrupted one prints."""

EXIT_INTERRUPTED = 130  # the shell's 128 + SIGINT
INTERRUPTED_MESSAGE = "interrupted"  # the one line an interrupted command prints
