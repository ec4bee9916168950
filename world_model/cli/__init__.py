"""The `lagnet` command line: parser and dispatch in :mod:`world_model.cli.commands`, long commands beside it."""

from world_model.cli.commands import UsageError, build_parser, main

__all__ = ["main", "build_parser", "UsageError"]
