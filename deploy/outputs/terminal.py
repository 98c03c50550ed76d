"""The Rich consoles the command line prints on: results to stdout, errors and warnings to stderr."""

from __future__ import annotations

from rich.console import Console

console = Console()
err_console = Console(stderr=True)
