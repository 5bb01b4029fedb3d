"""Exit statuses of the `radfoam` commands beyond click's own (0 done, 1 error, 2 usage)."""

EXIT_INTERRUPTED = 130  # the shell's 128 + SIGINT
