"""``kinlog record`` and ``kinlog view``: a session to one ``.rrd`` (the layout is in
``kinlog.record``), and a recording opened in the viewer rerun-sdk ships."""

from __future__ import annotations

import subprocess
import sys
import tempfile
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

DEFAULT_COMPARED = ("centre", "average")
"""Methods ``record`` adds to the primary when the session has mocap and no ``--methods``
is given: the overview's error panel then compares the filter with the simple baselines."""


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
        int | None,
        typer.Option(
            help="Port for --spawn (default 9876, the viewer's) or --serve (default 9877).",
            min=1,
            max=65535,
        ),
    ] = None,
    web: Annotated[
        bool,
        typer.Option(
            "--web",
            metavar="",
            help="Then serve the recording in Rerun's web viewer on loopback; prints the URL.",
        ),
    ] = False,
    web_port: Annotated[
        int, typer.Option(help="HTTP port of the web viewer (--web).", min=1, max=65535)
    ] = 9090,
    focus_joint: Annotated[
        str,
        typer.Option(
            help="The joint of the trust panel: each sensor's weight in it over time.",
        ),
    ] = "KneeRight",
    preset: PresetAlias = None,
    smooth: SmoothAlias = False,
    json_out: JsonFlag = False,
) -> None:
    """Record a session to a Rerun .rrd: sources, fused skeletons, trust, diagnostics, errors.

    ``--method`` is the primary method, logged with every diagnostic; ``--methods`` adds
    methods logged with their skeleton and error (default with mocap: centre and average,
    so the overview compares them)."""
    from kinlog.record.live import LiveOptions, serve_web_viewer

    live = LiveOptions(spawn=spawn, connect=connect, serve=serve, port=port)
    live.check()  # a dead --connect or a taken --serve port fails before any heavy work
    from fusion import METHOD_NAMES
    from kinlog.evaluate.truth import mocap_truth
    from kinlog.record.recorder import RecordOptions, record_session
    from kinlog.session.directory import open_session
    from kinlog.session.sync import coverage_line

    session = open_session(session_dir)
    primary = chosen_method(method, preset, smooth)
    extra = split_methods(methods)
    if methods is None and session.manifest.mocap:
        extra = list(DEFAULT_COMPARED)
    chosen = tuple(dict.fromkeys([primary, *extra]))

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
        focus_joint=focus_joint,
    )
    if web and serve:
        raise KinlogError("--web serves the recording itself; drop --serve")
    scratch = None
    if web and output is None:  # the web viewer serves a file: a temporary one
        scratch = tempfile.TemporaryDirectory(prefix="kinlog-web-")
        output = Path(scratch.name) / f"{session.manifest.name}.rrd"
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
        "coverage": summary.coverage,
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
        + (f"; open it with: rerun {summary.path}" if summary.path and not scratch else "")
    )
    covered = coverage_line(summary.coverage)
    if covered:
        say(f"coverage: {covered}")
    if web and summary.path is not None:
        serve_web_viewer(summary.path, web_port, port)
    if scratch is not None:
        scratch.cleanup()


@reports_errors
def view_command(
    recording: Annotated[Path, typer.Argument(help="A .rrd recording.")],
    web: Annotated[
        bool,
        typer.Option(
            "--web", metavar="", help="Serve Rerun's web viewer on loopback and print its URL."
        ),
    ] = False,
    web_port: Annotated[
        int, typer.Option(help="HTTP port of the web viewer (--web).", min=1, max=65535)
    ] = 9090,
    port: Annotated[
        int | None,
        typer.Option(help="gRPC port the web viewer reads from (--web; default 9877).", min=1),
    ] = None,
) -> None:
    """Open a recording in the Rerun viewer that ships with rerun-sdk (or, with --web, in a
    browser: no display needed)."""
    from kinlog.record.live import has_display, serve_web_viewer

    if not recording.is_file():
        raise KinlogError(f"{recording}: no such recording")
    if web:
        raise typer.Exit(serve_web_viewer(recording, web_port, port))
    if not has_display():
        raise KinlogError(
            "no display here (DISPLAY and WAYLAND_DISPLAY unset) for the native viewer; "
            f"use: kinlog view {recording} --web"
        )
    done = subprocess.run(
        [sys.executable, "-m", "rerun", str(recording)], stderr=subprocess.PIPE, text=True
    )
    if done.returncode != 0 and any(
        word in done.stderr.lower() for word in ("winit", "display", "wayland", "x11")
    ):
        raise KinlogError(
            f"the native viewer cannot open a window here; use: kinlog view {recording} --web"
        )
    sys.stderr.write(done.stderr)
    raise typer.Exit(done.returncode)
