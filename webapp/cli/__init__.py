"""The `sopra` command line: one module per command group, shared flags in `common`."""

from webapp.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
