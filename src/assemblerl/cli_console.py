"""The console every CLI command prints to, and its one-line error exit."""

from __future__ import annotations

from pathlib import Path
from typing import NoReturn, Optional

import typer
from rich.console import Console
from rich.markup import escape

console = Console(width=110)

# typer needs Optional here on Python 3.10 (it reads the annotation at run time)
OptionalPath = Optional[Path]  # noqa: UP045
OptionalInt = Optional[int]  # noqa: UP045
OptionalStr = Optional[str]  # noqa: UP045
OptionalNames = Optional[list[str]]  # noqa: UP045
"""A repeatable option or variadic argument; None when not given."""


def fail(exc: Exception | str) -> NoReturn:
    """Print ``error: <exc>`` on one line, however long (paths are not wrapped, and the
    message is text, not rich markup), and exit with code 2."""
    console.print(f"[red]error:[/red] {escape(str(exc))}", soft_wrap=True)
    raise typer.Exit(2)
