"""The ``kinlog`` command line: typer commands over the pipeline modules.

Conventions (DESIGN.md): every command that reads has ``--json``, machine output goes to
stdout, progress and logs to stderr; kinlog's own errors print as one line on stderr and exit
1 (typer's argument errors exit 2).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import pyarrow as pa
import typer
from rich.table import Table

from converters.arrow_file import ArrowReader, write_arrow
from converters.base import ConversionReport, SkeletonReader
from converters.registry import FORMATS, open_reader
from converters.rosbag import bag_topics, is_bag
from fusion import METHOD_NAMES, FusionConfig
from kinlog.cli.calibrate import calibrate_command
from kinlog.cli.curate import curate_command
from kinlog.cli.demo import demo_command
from kinlog.cli.evaluate import evaluate_command, tune_command
from kinlog.cli.export import export_command
from kinlog.cli.progress import progress_bar
from kinlog.cli.record import record_command, view_command
from kinlog.cli.simulate import simulate_command
from kinlog.cli.support import JsonFlag, reports_errors, stdout
from kinlog.config import load_config
from kinlog.errors import KinlogError
from kinlog.io.interchange import fused_outputs
from kinlog.io.summary import StreamSummary, inspect_json
from kinlog.session.directory import create_session, open_session, session_summary

app = typer.Typer(
    name="kinlog",
    help="Multi-Kinect skeleton capture: convert, fuse, record to Rerun, evaluate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
FormatOption = Annotated[
    str | None,
    typer.Option("--format", help=f"Input format, instead of detection: {', '.join(FORMATS)}."),
]
SourceOption = Annotated[
    str | None, typer.Option("--source", help="Source name stored in the rows (default: stem).")
]
UnitsOption = Annotated[
    str | None, typer.Option(help="BVH: units of the file (m, cm, mm, inch, cmu or a factor).")
]
TopicOption = Annotated[str | None, typer.Option(help="ROS bag / MCAP: the topic to read.")]
MappingOption = Annotated[
    Path | None, typer.Option(help="ROS bag: TOML mapping of tf frames or poses to joints.")
]
FixedFrameOption = Annotated[
    str | None, typer.Option(help="ROS bag: the tf frame positions are expressed in.")
]
OrientationsOption = Annotated[
    Path | None,
    typer.Option("--orientations", help="Azure CSV: orientation file to merge by timestamp."),
]


def _tracked_batches(reader: SkeletonReader, summary: StreamSummary) -> Iterator[pa.RecordBatch]:
    """The reader's batches, folded into ``summary`` and shown on a progress bar."""
    total = reader.path.stat().st_size
    with progress_bar(f"reading {reader.path.name}", total) as update:
        for batch in reader.batches():
            summary.add(batch)
            update(reader.position())
            yield batch


@app.command()
@reports_errors
def convert(
    input: Annotated[Path, typer.Argument(help="Capture file to convert.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Arrow IPC file to write.")],
    format: FormatOption = None,
    source: SourceOption = None,
    orientations: OrientationsOption = None,
    units: UnitsOption = None,
    topic: TopicOption = None,
    mapping: MappingOption = None,
    fixed_frame: FixedFrameOption = None,
    json_out: JsonFlag = False,
) -> None:
    """Convert a capture file into kinlog's Arrow schema (written atomically)."""
    options = {"orientations": orientations, "units": units, "topic": topic,
               "mapping": mapping, "fixed_frame": fixed_frame}  # fmt: skip
    with open_reader(input, format, source, **options) as reader:
        summary = StreamSummary(source or input.stem, reader.meta)
        report = write_arrow(output, reader.schema, _tracked_batches(reader, summary),
                             reader.report)  # fmt: skip
    _print_summaries([(summary, report)], json_out)
    if not json_out:
        dropped = sum(report.dropped.values())
        print(f"wrote {output}: {report.rows} rows from {report.records} records, "
              f"{dropped} dropped", file=sys.stderr)  # fmt: skip


@app.command()
@reports_errors
def inspect(
    paths: Annotated[list[Path], typer.Argument(help="Capture or kinlog Arrow files.")],
    format: FormatOption = None,
    orientations: OrientationsOption = None,
    json_out: JsonFlag = False,
) -> None:
    """Summarise streams or sessions: skeleton, frames, bodies, rate, gaps, tracking per joint.

    A directory is a session: its manifest (reference, fused skeleton, offsets, transforms)
    is summarised with each of its sources. A ROS bag (file or ROS 2 bag directory) lists its
    topics with their types and message counts."""
    if len(paths) == 1 and is_bag(paths[0]):
        _inspect_bag(paths[0], json_out)
        return
    if len(paths) == 1 and paths[0].is_dir():
        _inspect_session(paths[0], json_out)
        return
    results = []
    for path in paths:
        with open_reader(path, format, orientations=orientations) as reader:
            summary = StreamSummary(path.stem, reader.meta)
            for _ in _tracked_batches(reader, summary):
                pass
            results.append((summary, reader.report))
    _print_summaries(results, json_out)


def _inspect_bag(path: Path, json_out: bool) -> None:
    doc = bag_topics(path)
    if json_out:
        print(json.dumps(doc, indent=2))
        return
    for topic in doc["topics"]:
        stdout.print(f"{topic['name']}  {topic['type']}  {topic['count']} messages")


def _inspect_session(directory: Path, json_out: bool) -> None:
    session = open_session(directory)
    results = []
    for spec in session.manifest.sources:
        with ArrowReader(directory / spec.file) as reader:
            summary = StreamSummary(spec.name, reader.meta)
            for _ in _tracked_batches(reader, summary):
                pass
            results.append((summary, reader.report))
    doc = inspect_json(results)
    doc["session"] = session_summary(session)
    if json_out:
        print(json.dumps(doc, indent=2))
        return
    info = doc["session"]
    stdout.print(f"[bold]session {info['name']}[/bold]: reference {info['reference']}, "
                 f"fused skeleton {info['skeleton']}")  # fmt: skip
    for name, src in info["sources"].items():
        stdout.print(f"  {name}: {src['role']}, {src['file']}, clock offset "
                     f"{src['clock_offset_ns'] / 1e6:.3f} ms, {src['calibration_state']} "
                     f"({src['transform_source']})"
                     + (", outside the session" if src["outside_session"] else ""))  # fmt: skip
    if not info["calibrated"]:
        stdout.print("  not calibrated: " + ", ".join(
            n for n, st in info["calibration"].items() if st == "uncalibrated"))  # fmt: skip
    _print_summaries(results, json_out=False)


def _print_summaries(results: list[tuple[StreamSummary, ConversionReport]], json_out: bool) -> None:
    doc = inspect_json(results)
    if json_out:
        print(json.dumps(doc, indent=2))
        return
    for src in doc["sources"]:  # type: ignore[attr-defined]
        _print_source(src)
    if doc["dropped"]:
        stdout.print("dropped: " + ", ".join(f"{k}: {v}" for k, v in doc["dropped"].items()))


def _print_source(src: dict) -> None:  # type: ignore[type-arg]
    rate = "?" if src["rate_hz"] is None else f"{src['rate_hz']:.2f} Hz"
    stdout.print(
        f"[bold]{src['name']}[/bold]  {src['format']} -> {src['skeleton']} "
        f"({src['coordinates']})\n"
        f"  {src['rows']} rows, {src['frames']} frames, {src['bodies']} bodies, {rate}, "
        f"{src['duration_s']:.2f} s, {len(src['gaps'])} gaps "
        f"({src['dropped_frames']} frames missing)"
    )
    table = Table("joint", "tracked", "inferred", "missing", box=None, pad_edge=False)
    for name, share in src["joints"].items():
        table.add_row(name, *(f"{100 * share[k]:.1f} %" for k in ("tracked", "inferred",
                                                                    "missing")))  # fmt: skip
    stdout.print(table)


session_app = typer.Typer(help="Capture sessions: several sources on one clock.",
                          no_args_is_help=True)  # fmt: skip
app.add_typer(session_app, name="session")


def _named(values: list[str], option: str) -> list[tuple[str, Path]]:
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
) -> None:
    """Convert capture files into a session directory with its session.toml."""
    session = create_session(
        directory,
        _named(kinect, "--kinect"),
        _named(mocap or [], "--mocap"),
        reference,
        calibration,
        name,
    )
    print(f"created session {session.manifest.name} in {directory} with "
          f"{len(session.manifest.sources)} sources", file=sys.stderr)  # fmt: skip


BodyOption = Annotated[
    int | None,
    typer.Option(
        help="Fused body id to fuse, as 'kinlog sync --json' lists them under 'bodies' "
        "(default: the main subject, the body seen most)."
    ),
]


@app.command()
@reports_errors
def sync(
    directory: Annotated[Path, typer.Argument(help="Session directory.")],
    estimate_offsets: Annotated[
        bool,
        typer.Option(
            "--estimate-offsets",
            help="Estimate clock offsets from the motion and save them.",
        ),
    ] = False,
    body: BodyOption = None,
    json_out: JsonFlag = False,
) -> None:
    """Match every Kinect's frames to the reference's grid and report the accounting."""
    session = open_session(directory)
    offsets = {}
    if estimate_offsets:
        estimates = session.estimate_offsets(body)
        session.set_offsets({n: e.offset_ns for n, e in estimates.items()})
        offsets = {n: {"coarse_ms": e.coarse_ns / 1e6, "offset_ms": e.offset_ns / 1e6,
                       "correlation": round(e.correlation, 4), "pairs": e.pairs}
                   for n, e in estimates.items()}  # fmt: skip
    report = session.plan(body).report()
    if offsets:
        report["offsets"] = offsets
    if json_out:
        print(json.dumps(report, indent=2))
        return
    grid = report["grid"]
    stdout.print(f"grid: {grid['frames']} frames at {grid['rate_hz']:.3f} Hz")  # type: ignore[index]
    segments = grid["segments"]  # type: ignore[index]
    if len(segments) > 1:
        stdout.print(f"grid in {len(segments)} segments: every sensor was silent longer than "
                     "the gap bound between them (max_gap_s)")  # fmt: skip
    for name, est in offsets.items():
        stdout.print(f"offset {name}: {est['offset_ms']:.3f} ms (coarse {est['coarse_ms']:.3f}, "
                     f"correlation {est['correlation']:.2f})")  # fmt: skip
    for pair, d in report["pairs"].items():  # type: ignore[attr-defined]
        stdout.print(f"{pair}: {d['matched']} frames paired, median {d['median_ms']} ms "
                     f"(min {d['min_ms']}, max {d['max_ms']})")  # fmt: skip
    for name, src in report["sources"].items():  # type: ignore[attr-defined]
        stdout.print(
            f"{name}: {src['matched']} of {src['rows']} rows on the grid, "
            f"out of order {src['out_of_order']}, unmatched {src['unmatched']}"
        )


@app.command()
@reports_errors
def fuse(
    directory: Annotated[Path, typer.Argument(help="Session directory.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Fused Arrow file.")],
    preset: Annotated[
        str, typer.Option(help="Fusion method: " + ", ".join(METHOD_NAMES))
    ] = "default",
    config: Annotated[Path | None, typer.Option(help="Fusion config TOML.")] = None,
    diagnostics: Annotated[
        Path | None,
        typer.Option(help="Diagnostics Parquet (default: OUTPUT with .diagnostics.parquet)."),
    ] = None,
    no_diagnostics: Annotated[bool, typer.Option("--no-diagnostics")] = False,
    smooth: Annotated[
        bool, typer.Option("--smooth", help="Fuse with 'smoothed' (default + RTS smoothing).")
    ] = False,
    body: BodyOption = None,
    json_out: JsonFlag = False,
) -> None:
    """Fuse the session's Kinects; write the fused stream and the diagnostics."""
    session = open_session(directory)
    fusion_config = load_config(config) if config else FusionConfig()
    preset = "smoothed" if smooth else preset
    plan = session.plan(body)
    diag = None if no_diagnostics else (
        diagnostics or output.with_name(output.stem + ".diagnostics.parquet"))  # fmt: skip
    outputs = fused_outputs(session, output, diag, plan.grid.rate_hz)
    with outputs, progress_bar("fusing", plan.grid.frames) as update:
        for frame, (_, result) in enumerate(session.fuse(preset, fusion_config, plan)):
            outputs.add(frame, result)
            if frame % 256 == 0:
                update(frame)
    doc = {"fused": str(output), "diagnostics": None if diag is None else str(diag),
           "frames": plan.grid.frames, "method": preset,
           "sync": plan.report()}  # fmt: skip
    if json_out:
        print(json.dumps(doc, indent=2))
    else:
        print(
            f"fused {plan.grid.frames} frames with {preset} into {output}"
            + ("" if diag is None else f", diagnostics in {diag}"),
            file=sys.stderr,
        )


# Commands defined beside the modules they drive, registered here (one line each).
app.command("demo")(demo_command)
app.command("record")(record_command)
app.command("calibrate")(calibrate_command)
app.command("view")(view_command)
app.command("export")(export_command)
app.command("evaluate")(evaluate_command)
app.command("tune")(tune_command)
app.command("curate")(curate_command)
app.command("simulate")(simulate_command)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
