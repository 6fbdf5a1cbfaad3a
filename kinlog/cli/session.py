"""``kinlog session create``, ``kinlog sync`` and ``kinlog fuse``: sessions on one clock, and
the fused stream with its diagnostics."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from kinlog.cli.support import (
    BodyOption,
    ConfigOption,
    JsonFlag,
    MethodOption,
    PresetAlias,
    SmoothAlias,
    chosen_method,
    emit_json,
    fusion_config,
    progress,
    reports_errors,
    say,
    stdout,
)
from kinlog.errors import KinlogError

session_app = typer.Typer(
    help="Capture sessions: several sources on one clock.",
    no_args_is_help=True,
    rich_markup_mode=None,
)


def named(values: list[str], option: str) -> list[tuple[str, Path]]:
    """``NAME=FILE`` option values as (name, path) pairs."""
    pairs = []
    for value in values:
        name, sep, file = value.partition("=")
        if not sep or not name or not file:
            raise KinlogError(f"{option} takes NAME=FILE, got {value!r}")
        pairs.append((name, Path(file)))
    return pairs


@session_app.command("create")
@reports_errors
def session_create(
    directory: Annotated[Path, typer.Argument(help="New session directory.")],
    kinect: Annotated[list[str], typer.Option(help="A Kinect source, NAME=FILE (repeat).")],
    mocap: Annotated[list[str] | None, typer.Option(help="A mocap source, NAME=FILE.")] = None,
    reference: Annotated[
        str | None, typer.Option(help="Reference Kinect (default: the first).")
    ] = None,
    calibration: Annotated[
        Path | None, typer.Option(help="Known extrinsics, TOML or JSON: {sensor: 4x4}.")
    ] = None,
    name: Annotated[str | None, typer.Option(help="Session name (default: folder).")] = None,
    orientations: Annotated[
        list[str] | None,
        typer.Option(help="Azure CSV: a source's orientation file, NAME=FILE (repeat)."),
    ] = None,
) -> None:
    """Convert capture files into a session directory with its session.toml."""
    from kinlog.session.directory import create_session

    session = create_session(
        directory,
        named(kinect, "--kinect"),
        named(mocap or [], "--mocap"),
        reference,
        calibration,
        name,
        orientations=dict(named(orientations or [], "--orientations")),
    )
    say(
        f"created session {session.manifest.name} in {directory} with "
        f"{len(session.manifest.sources)} sources"
    )


@session_app.command("add")
@reports_errors
def session_add(
    directory: Annotated[Path, typer.Argument(help="Session directory.")],
    kinect: Annotated[str | None, typer.Option(help="A Kinect source, NAME=FILE.")] = None,
    azure: Annotated[
        str | None, typer.Option(help="An Azure Kinect source, NAME=FILE (checked to be one).")
    ] = None,
    mocap: Annotated[str | None, typer.Option(help="A mocap source, NAME=FILE.")] = None,
    orientations: Annotated[
        Path | None, typer.Option(help="Azure CSV: the source's orientation file.")
    ] = None,
) -> None:
    """Add one source to an existing session (atomic: a failed add changes nothing)."""
    from kinlog.session.edit import add_source

    given = [(kind, value) for kind, value in (("kinect", kinect), ("azure", azure),
                                               ("mocap", mocap)) if value]  # fmt: skip
    if len(given) != 1:
        raise KinlogError("give exactly one of --kinect, --azure or --mocap NAME=FILE")
    kind, value = given[0]
    ((name, path),) = named([value], f"--{kind}")
    session = add_source(directory, name, path, kind, orientations)
    spec = session.manifest.source(name)
    say(f"added {spec.role} {name} ({spec.skeleton}) to {session.manifest.name}; "
        + ("calibrate and sync it (kinlog calibrate, kinlog sync --estimate-offsets)"
           if spec.role == "kinect" else "map its joints in session.toml (joint_map)"))  # fmt: skip


@session_app.command("remove")
@reports_errors
def session_remove(
    directory: Annotated[Path, typer.Argument(help="Session directory.")],
    source: Annotated[str, typer.Argument(help="Name of the source to remove.")],
    reference: Annotated[
        str | None,
        typer.Option(help="New reference Kinect, needed when removing the reference."),
    ] = None,
) -> None:
    """Remove a source from a session: from session.toml, then its Arrow file."""
    from kinlog.session.edit import remove_source

    manifest = remove_source(directory, source, reference).manifest
    say(f"removed {source} from {manifest.name}; {len(manifest.sources)} sources left, "
        f"reference {manifest.reference}")  # fmt: skip


@reports_errors
def sync_command(
    directory: Annotated[Path, typer.Argument(help="Session directory.")],
    estimate_offsets: Annotated[
        bool,
        typer.Option(
            "--estimate-offsets",
            metavar="",
            help="Estimate clock offsets from the motion and save them in the manifest.",
        ),
    ] = False,
    body: BodyOption = None,
    json_out: JsonFlag = False,
) -> None:
    """Match every Kinect's frames to the reference's grid and report the accounting."""
    from kinlog.session.directory import open_session

    session = open_session(directory)
    offsets = {}
    if estimate_offsets:
        estimates = session.estimate_offsets(body)
        session.set_offsets({n: e.offset_ns for n, e in estimates.items()})
        offsets = {n: {"coarse_ms": e.coarse_ns / 1e6, "offset_ms": e.offset_ns / 1e6,
                       "correlation": round(e.correlation, 4), "pairs": e.pairs}
                   for n, e in estimates.items()}  # fmt: skip
    report: dict[str, Any] = session.plan(body).report()
    if offsets:
        report["offsets"] = offsets
    if json_out:
        emit_json(report)
        return
    grid = report["grid"]
    stdout.print(f"grid: {grid['frames']} frames at {grid['rate_hz']:.3f} Hz")
    segments = grid["segments"]
    if len(segments) > 1:
        stdout.print(f"grid in {len(segments)} segments: every sensor was silent longer than "
                     "the gap bound between them (max_gap_s)")  # fmt: skip
    for name, est in offsets.items():
        stdout.print(f"offset {name}: {est['offset_ms']:.3f} ms (coarse {est['coarse_ms']:.3f}, "
                     f"correlation {est['correlation']:.2f})")  # fmt: skip
    for pair, d in report["pairs"].items():
        stdout.print(f"{pair}: {d['matched']} frames paired, median {d['median_ms']} ms "
                     f"(min {d['min_ms']}, max {d['max_ms']})")  # fmt: skip
    for name, src in report["sources"].items():
        stdout.print(
            f"{name}: {src['matched']} of {src['rows']} rows on the grid, "
            f"out of order {src['out_of_order']}, unmatched {src['unmatched']}"
        )


@reports_errors
def fuse_command(
    directory: Annotated[Path, typer.Argument(help="Session directory.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Fused Arrow file.")],
    method: MethodOption = None,
    config: ConfigOption = None,
    diagnostics: Annotated[
        Path | None,
        typer.Option(help="Diagnostics Parquet (default: OUTPUT with .diagnostics.parquet)."),
    ] = None,
    no_diagnostics: Annotated[
        bool,
        typer.Option(
            "--no-diagnostics", metavar="", help="Write the fused stream only, no diagnostics."
        ),
    ] = False,
    body: BodyOption = None,
    preset: PresetAlias = None,
    smooth: SmoothAlias = False,
    json_out: JsonFlag = False,
) -> None:
    """Fuse the session's Kinects; write the fused stream and the diagnostics."""
    from kinlog.io.interchange import fused_outputs
    from kinlog.session.directory import open_session

    name = chosen_method(method, preset, smooth)
    fusion = fusion_config(config)
    session = open_session(directory)
    plan = session.plan(body)
    diag = None if no_diagnostics else (
        diagnostics or output.with_name(output.stem + ".diagnostics.parquet"))  # fmt: skip
    outputs = fused_outputs(session, output, diag, plan.grid.rate_hz)
    with outputs, progress("fusing", plan.grid.frames) as update:
        for block in session.run(name, fusion, plan):
            outputs.add_block(block.start, block.arrays[name])
            update(block.start + len(block))
    doc = {"fused": str(output), "diagnostics": None if diag is None else str(diag),
           "frames": plan.grid.frames, "method": name,
           "sync": plan.report()}  # fmt: skip
    if json_out:
        emit_json(doc)
    else:
        say(
            f"fused {plan.grid.frames} frames with {name} into {output}"
            + ("" if diag is None else f", diagnostics in {diag}")
        )
