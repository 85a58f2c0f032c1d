"""Command-line interface: one module per sub-command, each with ``add_args`` and ``main``."""
