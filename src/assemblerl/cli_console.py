"""The console every CLI command prints to, and its one-line error exit."""

from __future__ import annotations

from typing import NoReturn

import typer
from rich.console import Console
from rich.markup import escape

console = Console(width=110)


def fail(exc: Exception | str) -> NoReturn:
    """Print ``error: <exc>`` on one line, however long (paths are not wrapped, and the
    message is text, not rich markup), and exit with code 2."""
    console.print(f"[red]error:[/red] {escape(str(exc))}", soft_wrap=True)
    raise typer.Exit(2)
