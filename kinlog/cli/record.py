"""``kinlog record``: a session to one ``.rrd`` (see ``kinlog.record`` for the layout)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Annotated

import typer

from fusion import METHOD_NAMES, FusionConfig
from kinlog.cli.support import JsonFlag, reports_errors
from kinlog.config import load_config
from kinlog.errors import KinlogError
from kinlog.evaluate.truth import mocap_truth
from kinlog.record.live import LiveOptions
from kinlog.record.recorder import RecordOptions, record_session
from kinlog.session.directory import open_session


@reports_errors
def record_command(
    session_dir: Annotated[Path, typer.Argument(help="Session directory.")],
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="The .rrd file to write.")
    ] = None,
    preset: Annotated[str, typer.Option(help="Primary method, logged with its diagnostics.")] = (
        "default"
    ),
    methods: Annotated[
        list[str] | None,
        typer.Option(
            "--methods",
            help="More methods to log (skeleton and error); repeat or "
            "comma-separate. Known: " + ", ".join(METHOD_NAMES),
        ),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="Fusion config TOML.")] = None,
    no_diagnostics: Annotated[
        bool, typer.Option("--no-diagnostics", help="Skeletons and errors only.")
    ] = False,
    decimate: Annotated[int, typer.Option(help="Log every Nth grid frame.")] = 1,
    all_bodies: Annotated[
        bool,
        typer.Option("--all-bodies", help="Also log every other person, under world/*/body_<id>/."),
    ] = False,
    smooth: Annotated[
        bool,
        typer.Option(
            "--smooth",
            help="The primary method is 'smoothed' (default + RTS over the session).",
        ),
    ] = False,
    body: Annotated[
        int | None, typer.Option(help="Fused body id (default: the main subject).")
    ] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Start a viewer and stream to it.")] = (
        False
    ),
    connect: Annotated[
        str | None,
        typer.Option(help="Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy."),
    ] = None,
    serve: Annotated[
        bool,
        typer.Option(
            "--serve",
            help="Serve the recording over gRPC on loopback until Ctrl-C; viewers may join late.",
        ),
    ] = False,
    port: Annotated[int, typer.Option(help="Port for --spawn and --serve.")] = 9876,
    json_out: JsonFlag = False,
) -> None:
    """Record a session to a Rerun .rrd: sources, fused skeletons, diagnostics, errors."""
    extra = [m for value in methods or [] for m in value.split(",") if m]
    chosen = tuple(dict.fromkeys(["smoothed" if smooth else preset, *extra]))
    unknown = [m for m in chosen if m not in METHOD_NAMES]
    if unknown:
        raise KinlogError(f"unknown method {unknown[0]!r}; known: {', '.join(METHOD_NAMES)}")
    options = RecordOptions(
        methods=chosen,
        config=load_config(config) if config else FusionConfig(),
        diagnostics=not no_diagnostics,
        decimate=decimate,
        body=body,
        all_bodies=all_bodies,
    )
    live = LiveOptions(spawn=spawn, connect=connect, serve=serve, port=port)
    session = open_session(session_dir)
    truth = mocap_truth(session) if session.manifest.mocap else None
    summary = record_session(session, output, options, truth=truth, live=live)
    doc = {
        "rrd": None if summary.path is None else str(summary.path),
        "frames": summary.frames,
        "logged_frames": summary.logged_frames,
        "seconds": round(summary.seconds, 3),
        "bytes": summary.bytes,
        "entities": summary.entities,
        "sizes": summary.sizes,
    }
    if json_out:
        print(json.dumps(doc, indent=2))
    else:
        for family, size in summary.sizes.items():
            print(f"  {family:40} {size / 1e6:9.2f} MB uncompressed", file=sys.stderr)
        where = f"into {summary.path}" if summary.path else "live"
        print(
            f"recorded {summary.frames} frames ({len(summary.entities)} entities, "
            f"{summary.bytes / 1e6:.1f} MB) {where} in {summary.seconds:.1f} s"
            + (f"; open it with: rerun {summary.path}" if summary.path else ""),
            file=sys.stderr,
        )


@reports_errors
def view_command(
    recording: Annotated[Path, typer.Argument(help="A .rrd recording.")],
) -> None:
    """Open a recording in the Rerun viewer that ships with rerun-sdk."""
    if not recording.is_file():
        raise KinlogError(f"{recording}: no such recording")
    raise typer.Exit(subprocess.call([sys.executable, "-m", "rerun", str(recording)]))
