"""Shared CLI plumbing: domain errors become one clear line and exit code 2."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Annotated, TypeVar

import typer
from rich.console import Console

from egoavatar.errors import DependencyMissingError, EgoAvatarError

console = Console(stderr=True)
# the detectors' flip test, tri-state: unset runs each model as it was made to run
FlipTestOpt = Annotated[bool | None, typer.Option("--flip-test/--no-flip-test", help=(
    "Run the detectors with (or without) the flip test; default: as each model was made to run (the flip test, "
    "unless it was distilled into one pass)."))]
F = TypeVar("F", bound=Callable)


def handle_errors(fn: F) -> F:
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except DependencyMissingError as exc:
            console.print(f"[red]error:[/red] {exc}")
            sys.exit(3)
        except EgoAvatarError as exc:
            console.print(f"[red]error:[/red] {exc}")
            sys.exit(2)

    return wrapper  # type: ignore[return-value]
