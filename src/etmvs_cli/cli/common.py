"""What every command shares: console, error reporting, option parsing."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from etmvs_cli.errors import EtmvsError

console = Console(stderr=True, highlight=False, soft_wrap=True)
F = TypeVar("F", bound=Callable)


def fail(message: str) -> None:
    """Print one red line and exit with status 1."""
    console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)  # shown as written, [x] and all
    raise typer.Exit(1)


def reports_errors(func: F) -> F:
    """Turn the library's typed errors (and a Ctrl-C) into one line and a non-zero exit."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except EtmvsError as exc:
            fail(str(exc))
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/]: files already finished are kept, nothing is left half-written")
            sys.exit(130)

    return wrapper  # type: ignore[return-value]


def parse_int_list(value: str | None, option: str) -> list[int] | None:
    """``"0,3,7"`` -> ``[0, 3, 7]``; ``None`` or ``""`` -> ``None``."""
    if value is None or not value.strip():
        return None
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        fail(f"{option}: expected comma-separated integers, got {value!r}")


def parse_float_list(value: str, option: str) -> list[float]:
    try:
        return [float(v) for v in value.split(",") if v.strip()]
    except ValueError:
        fail(f"{option}: expected comma-separated numbers, got {value!r}")


def progress_bar() -> Progress:
    """A rich progress bar on stderr with count, elapsed and remaining time."""
    return Progress(
        TextColumn("[bold blue]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


def parse_size(value: str | None, option: str) -> tuple[int, int] | None:
    """``"512x640"`` (height x width) -> ``(512, 640)``; ``None`` or ``""`` -> ``None``."""
    if value is None or not value.strip():
        return None
    parts = value.lower().replace(",", "x").split("x")
    try:
        height, width = (int(p) for p in parts)
    except ValueError:
        fail(f"{option}: expected HEIGHTxWIDTH such as 512x640, got {value!r}")
    if height < 1 or width < 1:
        fail(f"{option}: both sides must be positive, got {value!r}")
    return height, width
