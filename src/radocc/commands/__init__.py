"""Subcommands of the ``radocc`` CLI, one module each."""
