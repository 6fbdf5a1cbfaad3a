"""What every CLI command shares: the one-line error wrapper, common options, stdout.

Commands live beside the modules they drive (``kinlog/cli.py`` for the core ones, others in
their own module) and are registered on the app in ``kinlog/cli.py``; they import from here,
never from ``kinlog.cli``, so no command module imports the app.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Annotated, ParamSpec, TypeVar

import typer
from rich.console import Console

from kinlog.errors import USER_ERRORS

stdout = Console(soft_wrap=True)
"""Human-readable results (tables); progress and logs go to stderr."""
P = ParamSpec("P")
R = TypeVar("R")


def reports_errors(command: Callable[P, R]) -> Callable[P, R]:
    """Turn kinlog's errors into one line on stderr and exit code 1."""

    @functools.wraps(command)
    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return command(*args, **kwargs)
        except USER_ERRORS as err:
            print(f"kinlog: error: {err}", file=sys.stderr)
            raise typer.Exit(1) from err

    return run


JsonFlag = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]
