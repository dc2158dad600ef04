"""Shared CLI plumbing: domain errors become one clear line and exit code 2."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import TypeVar

from rich.console import Console

from egoavatar.errors import DependencyMissingError, EgoAvatarError

console = Console(stderr=True)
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
