"""The `radfoam` command line, one module per command (installed as radfoam_cl.cli)."""
