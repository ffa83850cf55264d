"""The consoles every `phoenix` command prints to, and how a command refuses bad input."""

from __future__ import annotations

import typer
from rich.console import Console

console = Console()
err_console = Console(stderr=True, soft_wrap=True)


def fail(message: str) -> None:
    """Print `error: message` to stderr and exit with status 2 (typer's usage-error code)."""
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(2)
