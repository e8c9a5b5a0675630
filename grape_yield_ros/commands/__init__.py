"""Subcommands of ``grape-yield`` (see :mod:`grape_yield_ros.cli`)."""
