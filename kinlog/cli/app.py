"""The ``kinlog`` app: every command registered in one place, plus ``--version``.

Each command lives in the module of its family (``convert``, ``session``, ``record``,
``evaluate``, ``export``, ``calibrate``, ``simulate``, ``demo``, ``curate``); those modules
import their heavy dependencies inside the commands, so ``kinlog --help`` starts fast.
Failures follow ``kinlog.cli.support.reports_errors``: one ``kinlog: error:`` line, exit 1
(typer's own usage errors exit 2).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import Annotated

import typer

from kinlog.cli.calibrate import calibrate_command
from kinlog.cli.convert import convert_command, inspect_command
from kinlog.cli.curate import curate_command
from kinlog.cli.demo import demo_command
from kinlog.cli.evaluate import evaluate_command, tune_command
from kinlog.cli.export import export_command
from kinlog.cli.record import record_command, view_command
from kinlog.cli.session import fuse_command, session_app, sync_command
from kinlog.cli.simulate import simulate_command

app = typer.Typer(
    name="kinlog",
    help="Multi-Kinect skeleton capture: convert, fuse, record to Rerun, evaluate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def kinlog_version() -> str:
    """The installed kinlog's version (the package metadata), or ``unknown`` in a bare tree."""
    try:
        return version("kinlog")
    except PackageNotFoundError:
        return "unknown"


def _print_version(value: bool) -> None:
    if value:
        print(f"kinlog {kinlog_version()}")
        raise typer.Exit()


@app.callback()
def _main(
    _version: Annotated[
        bool,
        typer.Option(
            "--version",
            metavar="",
            help="Print kinlog's version and exit.",
            callback=_print_version,
            is_eager=True,
        ),
    ] = False,
) -> None:
    """Multi-Kinect skeleton capture: convert, fuse, record to Rerun, evaluate."""


app.command("convert")(convert_command)
app.command("inspect")(inspect_command)
app.add_typer(session_app, name="session")
app.command("sync")(sync_command)
app.command("fuse")(fuse_command)
app.command("calibrate")(calibrate_command)
app.command("record")(record_command)
app.command("view")(view_command)
app.command("export")(export_command)
app.command("evaluate")(evaluate_command)
app.command("tune")(tune_command)
app.command("demo")(demo_command)
app.command("simulate")(simulate_command)
app.command("curate")(curate_command)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
