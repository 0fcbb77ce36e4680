"""What every `launch-scenario` command shares: its consoles, progress bars and the exit on bad input."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import Any

import typer
from rich.console import Console

# A pipe or CI log gets a wide fixed width, so the results table is not squeezed to 80 columns.
console = Console() if sys.stdout.isatty() else Console(width=160)
error_console = Console(stderr=True, soft_wrap=True)  # error messages hold paths: never break them across lines


def progress_bar_on_stderr(label: str, count_format: str, progress: bool) -> Any:
    """launcher.run.progress_bar on stderr; only a terminal gets it (a pipe would keep its last
    frame as stray lines)."""
    from launcher.run import progress_bar

    return progress_bar(label, count_format, error_console, progress and error_console.is_terminal)


@contextlib.contextmanager
def input_errors_exit() -> Iterator[None]:
    """Bad input ends a command with a clear message: exit 1 for a refused overwrite, 2 otherwise."""
    from rich.markup import escape

    try:
        yield
    except FileExistsError as error:
        error_console.print(f"[red]refused:[/red] {escape(str(error))}")
        raise typer.Exit(1) from error
    except (ValueError, FileNotFoundError) as error:
        error_console.print(f"[red]error:[/red] {escape(str(error))}")
        raise typer.Exit(2) from error
