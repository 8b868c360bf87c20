"""The console every CLI command prints to, and its one-line error exit."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Annotated, NoReturn, Optional

import typer
from rich.console import Console
from rich.markup import escape

from assemblerl.errors import AssemblerlWarning

console = Console(width=110)
err_console = Console(width=110, stderr=True)
"""Errors, warnings and interrupts go to stderr, so that a command's output
(``environment --json``, a table) can be piped or redirected on its own."""

# typer needs Optional here on Python 3.10 (it reads the annotation at run time)
OptionalPath = Optional[Path]  # noqa: UP045
OptionalInt = Optional[int]  # noqa: UP045
OptionalStr = Optional[str]  # noqa: UP045
OptionalNames = Optional[list[str]]  # noqa: UP045
"""A repeatable option or variadic argument; None when not given."""

LibraryOpt = Annotated[
    OptionalPath,
    typer.Option(
        "--library",
        "-l",
        help="Folder of IKEA-format XMLs (default: $ASSEMBLERL_LIBRARY, else procedural).",
    ),
]
"""The ``--library`` option of the commands that load one furniture by name."""


def fail(exc: Exception | str) -> NoReturn:
    """Print ``error: <exc>`` on one line, however long (paths are not wrapped, and the
    message is text, not rich markup), and exit with code 2."""
    err_console.print(f"[red]error:[/red] {escape(str(exc))}", soft_wrap=True)
    raise typer.Exit(2)


def interrupted(exc: Exception) -> NoReturn:
    """Print what a Ctrl-C stopped (one line: where, and how to go on) and exit with
    130, the shell's code for an interrupt."""
    err_console.print(f"[yellow]{escape(str(exc))}[/yellow]", soft_wrap=True)
    raise typer.Exit(130) from None


_PYTHON_SHOWWARNING = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """assemblerl's warnings about the user's input as one ``warning: <message>`` line
    (Python's format adds the package's source line, which is not the user's); others
    as Python shows them."""
    if issubclass(category, AssemblerlWarning):
        err_console.print(f"[yellow]warning:[/yellow] {escape(str(message))}", soft_wrap=True)
    else:
        _PYTHON_SHOWWARNING(message, category, filename, lineno, file, line)


def show_warnings_as_lines() -> None:
    """Route :func:`warnings.showwarning` through :func:`_show_warning` (the CLI's
    callback does it before every command)."""
    warnings.showwarning = _show_warning
