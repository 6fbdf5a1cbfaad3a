"""What every CLI command shares: the one-line error contract, the option vocabulary, output.

Commands live in ``kinlog/cli/`` (one module per command family) and are registered on the
app in ``kinlog/cli/app.py``; they import from here, never from the app.

The vocabulary: ``--method`` picks one fusion method wherever one is chosen, ``--methods``
several (repeat or comma-separate), ``smoothed`` is the one way to smooth; ``--preset`` and
``--smooth`` are kept as documented, deprecated aliases that print a one-line notice.
``--config`` is a fusion config TOML, ``--body`` a fused body id, ``--json`` machine output.

Output: data (tables, ``--json``) on stdout through :data:`stdout` / :func:`emit_json`;
messages through :func:`say` on stderr; progress bars (:func:`progress`) only when stderr is
a terminal, so scripts see clean stderr.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, ParamSpec, Protocol, TypeVar

import typer
from rich.console import Console

from kinlog.errors import USER_ERRORS, KinlogError

if TYPE_CHECKING:
    from fusion import FusionConfig

stdout = Console(soft_wrap=True)
"""Human-readable results (tables) on stdout."""
stderr = Console(stderr=True, soft_wrap=True, highlight=False)
"""Messages and progress on stderr."""
P = ParamSpec("P")
R = TypeVar("R")

METHODS_HELP = (
    "default, paper, centre, centre_kf, average, confidence_average, default_noswap, gated, "
    "smoothed (default + RTS smoothing)"
)
"""The method names, spelled out for help texts without importing fusion (start-up time);
``tests/test_cli.py`` checks it against ``fusion.METHOD_NAMES``."""


def reports_errors(command: Callable[P, R]) -> Callable[P, R]:
    """The failure contract a script can rely on: on a kinlog error stderr holds exactly one
    line, ``kinlog: error: ...``, and the exit code is 1."""

    @functools.wraps(command)
    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return command(*args, **kwargs)
        except USER_ERRORS as err:
            message = " ".join(str(err).split())
            print(f"kinlog: error: {message}", file=sys.stderr)
            raise typer.Exit(1) from err

    return run


def say(message: str) -> None:
    """A message for the person at the terminal: one line on stderr (never on stdout)."""
    print(message, file=sys.stderr)


def warn(message: str) -> None:
    """A warning on stderr, one line, prefixed so scripts can grep it."""
    print(f"kinlog: warning: {message}", file=sys.stderr)


def emit_json(doc: object) -> None:
    """Machine-readable output: ``doc`` as indented JSON on stdout."""
    print(json.dumps(doc, indent=2))


# -- shared options -------------------------------------------------------------------------
# Flags carry metavar="" so help shows no "<bool>" type label.

JsonFlag = Annotated[
    bool, typer.Option("--json", metavar="", help="Print machine-readable JSON on stdout.")
]
MethodOption = Annotated[
    str | None,
    typer.Option("--method", "-m", help=f"Fusion method: {METHODS_HELP}. [default: default]"),
]
PresetAlias = Annotated[
    str | None,
    typer.Option("--preset", help="Deprecated alias of --method.", hidden=True),
]
SmoothAlias = Annotated[
    bool,
    typer.Option(
        "--smooth", metavar="", help="Deprecated: the same as --method smoothed.", hidden=True
    ),
]
MethodsOption = Annotated[
    list[str] | None,
    typer.Option("--methods", help=f"Fusion methods, repeat or comma-separate: {METHODS_HELP}."),
]
ConfigOption = Annotated[
    Path | None, typer.Option("--config", help="Fusion config TOML (FusionConfig fields).")
]
BodyOption = Annotated[
    int | None,
    typer.Option(
        "--body",
        help="Fused body id, as 'kinlog sync --json' lists them under 'bodies' "
        "(default: the main subject, the body seen most).",
    ),
]


def chosen_method(
    method: str | None, preset: str | None = None, smooth: bool = False, default: str = "default"
) -> str:
    """The one method a command runs, from ``--method`` and its deprecated aliases.

    ``--preset NAME`` is ``--method NAME``; ``--smooth`` is ``--method smoothed`` and only
    combines with no method or ``default`` (``--preset centre --smooth`` used to run
    ``smoothed`` silently: it is refused now). Unknown names are refused by the pipeline."""
    if preset is not None:
        warn("--preset is deprecated; use --method")
        if method is not None and method != preset:
            raise KinlogError(f"--preset {preset} and --method {method} disagree; give --method")
        method = preset
    if smooth:
        warn("--smooth is deprecated; use --method smoothed")
        if method not in (None, "default", "smoothed"):
            raise KinlogError(
                f"--smooth smooths 'default', not {method!r}; give --method smoothed"
            )
        method = "smoothed"
    return method or default


def split_methods(values: list[str] | None) -> list[str]:
    """``--methods`` values, each possibly comma-separated, in order, without repeats."""
    return list(dict.fromkeys(m.strip() for v in values or [] for m in v.split(",") if m.strip()))


def fusion_config(path: Path | None) -> FusionConfig:
    """The ``--config`` file's fusion config, or the defaults without one."""
    from fusion import FusionConfig
    from kinlog.config import load_config

    return load_config(path) if path is not None else FusionConfig()


# -- progress -------------------------------------------------------------------------------


class Update(Protocol):
    """Report how far a job is, in the units of its total."""

    def __call__(self, completed: int) -> None: ...


@contextmanager
def progress(
    description: str, total: int, unit: str = "frames", delay_s: float = 1.0
) -> Iterator[Update]:
    """A progress bar on stderr for a job of ``total`` ``unit`` (``"bytes"`` shows sizes and
    speed, anything else counts items with their rate). Shown only when stderr is a terminal
    and only once the job has run ``delay_s``: short jobs and scripts print nothing."""
    if not sys.stderr.isatty():
        yield lambda completed: None
        return
    from rich.progress import (
        BarColumn,
        DownloadColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
        TransferSpeedColumn,
    )

    counted = (
        [DownloadColumn(), TransferSpeedColumn()]
        if unit == "bytes"
        else [MofNCompleteColumn(), TextColumn(unit)]
    )
    bar = Progress(
        TextColumn("{task.description}"), BarColumn(), *counted, TimeRemainingColumn(),
        console=stderr, transient=True,
    )  # fmt: skip
    task = bar.add_task(description, total=total)
    start = time.monotonic()
    started = False

    def update(completed: int) -> None:
        nonlocal started
        if not started and time.monotonic() - start >= delay_s:
            bar.start()
            started = True
        bar.update(task, completed=completed)

    try:
        yield update
    finally:
        if started:
            bar.stop()
