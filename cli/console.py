"""The consoles of the ``sde`` commands and their one way to fail: a red message, no traceback, an exit code."""

from __future__ import annotations

from typing import NoReturn

import typer
from rich.console import Console
from rich.markup import escape

console = Console(stderr=True)  # progress, errors and tables meant for a person
out_console = Console()  # results on stdout (tables, --json)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code`` (2: bad usage).

    The message is printed literally: paths and values with ``[brackets]`` are
    not taken for rich markup."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    raise typer.Exit(code)
