"""The `lagnet` command line: parser and dispatch in :mod:`world_model.cli.commands`, one module per
command beside it (arguments, check, work), what they share in :mod:`world_model.cli.common`."""

from world_model.cli.commands import UsageError, build_parser, main

__all__ = ["main", "build_parser", "UsageError"]
