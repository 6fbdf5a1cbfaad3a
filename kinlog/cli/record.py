"""``kinlog record`` and ``kinlog view``: a session to one ``.rrd`` (the layout is in
``kinlog.record``), and a recording opened in the viewer rerun-sdk ships."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Annotated

import typer

from kinlog.cli.support import (
    BodyOption,
    ConfigOption,
    JsonFlag,
    MethodOption,
    MethodsOption,
    PresetAlias,
    SmoothAlias,
    chosen_method,
    emit_json,
    fusion_config,
    reports_errors,
    say,
    split_methods,
)
from kinlog.errors import KinlogError


@reports_errors
def record_command(
    session_dir: Annotated[Path, typer.Argument(help="Session directory.")],
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="The .rrd file to write.")
    ] = None,
    method: MethodOption = None,
    methods: MethodsOption = None,
    config: ConfigOption = None,
    no_diagnostics: Annotated[
        bool, typer.Option("--no-diagnostics", metavar="", help="Skeletons and errors only.")
    ] = False,
    decimate: Annotated[int, typer.Option(help="Log every Nth grid frame.", min=1)] = 1,
    all_bodies: Annotated[
        bool,
        typer.Option(
            "--all-bodies",
            metavar="",
            help="Also log every other person, under world/*/body_<id>/.",
        ),
    ] = False,
    body: BodyOption = None,
    spawn: Annotated[
        bool, typer.Option("--spawn", metavar="", help="Start a viewer and stream to it.")
    ] = False,
    connect: Annotated[
        str | None,
        typer.Option(help="Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy."),
    ] = None,
    serve: Annotated[
        bool,
        typer.Option(
            "--serve",
            metavar="",
            help="Serve the recording over gRPC on loopback until Ctrl-C; viewers may join late.",
        ),
    ] = False,
    port: Annotated[
        int, typer.Option(help="Port for --spawn and --serve.", min=1, max=65535)
    ] = 9876,
    preset: PresetAlias = None,
    smooth: SmoothAlias = False,
    json_out: JsonFlag = False,
) -> None:
    """Record a session to a Rerun .rrd: sources, fused skeletons, diagnostics, errors.

    ``--method`` is the primary method, logged with every diagnostic; ``--methods`` adds
    methods logged with their skeleton and error."""
    from kinlog.evaluate.truth import mocap_truth
    from kinlog.record.live import LiveOptions
    from kinlog.record.recorder import RecordOptions, record_session
    from kinlog.session.directory import open_session

    primary = chosen_method(method, preset, smooth)
    chosen = tuple(dict.fromkeys([primary, *split_methods(methods)]))
    from fusion import METHOD_NAMES

    unknown = [m for m in chosen if m not in METHOD_NAMES]
    if unknown:
        raise KinlogError(f"unknown method {unknown[0]!r}; known: {', '.join(METHOD_NAMES)}")
    options = RecordOptions(
        methods=chosen,
        config=fusion_config(config),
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
        emit_json(doc)
        return
    for family, size in summary.sizes.items():
        say(f"  {family:40} {size / 1e6:9.2f} MB uncompressed")
    where = f"into {summary.path}" if summary.path else "live"
    say(
        f"recorded {summary.frames} frames ({len(summary.entities)} entities, "
        f"{summary.bytes / 1e6:.1f} MB) {where} in {summary.seconds:.1f} s"
        + (f"; open it with: rerun {summary.path}" if summary.path else "")
    )


@reports_errors
def view_command(
    recording: Annotated[Path, typer.Argument(help="A .rrd recording.")],
) -> None:
    """Open a recording in the Rerun viewer that ships with rerun-sdk."""
    if not recording.is_file():
        raise KinlogError(f"{recording}: no such recording")
    raise typer.Exit(subprocess.call([sys.executable, "-m", "rerun", str(recording)]))
