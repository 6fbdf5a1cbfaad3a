"""``kinlog convert`` and ``kinlog inspect``: capture files into kinlog's Arrow schema, and
summaries of streams, sessions and ROS bags.

Heavy modules (pyarrow, the converters) are imported inside the commands, so ``kinlog
--help`` starts fast.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from kinlog.cli.support import JsonFlag, emit_json, progress, reports_errors, say, stdout

if TYPE_CHECKING:
    import pyarrow as pa

    from converters.base import ConversionReport, SkeletonReader
    from kinlog.io.select import RowSelection
    from kinlog.io.summary import StreamSummary

FORMATS_HELP = (
    "ntu_skeleton, kinect_v2_csv, azure_kinect_csv, motive_csv, azure_kinect_json, c3d, bvh, "
    "ros1_bag, ros2_bag, kinlog_mcap, kinlog_arrow"
)
"""The ``--format`` names, spelled out for help without importing the converters;
``tests/test_cli.py`` checks them against ``converters.registry.FORMATS``."""

FormatOption = Annotated[
    str | None,
    typer.Option("--format", help=f"Input format, instead of detection: {FORMATS_HELP}."),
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
AllowTruncatedFlag = Annotated[
    bool,
    typer.Option(
        "--allow-truncated",
        metavar="",
        help="Convert the complete frames of a file shorter than its header says (the "
        "truncation is recorded in the report) instead of refusing it.",
    ),
]
MaxExtentOption = Annotated[
    float,
    typer.Option(
        "--max-extent",
        help="Positions farther than this from the sensor on any axis are set not tracked "
        "and counted, m.",
        min=0.0,
    ),
]
OrientationsOption = Annotated[
    Path | None,
    typer.Option("--orientations", help="Azure CSV: orientation file to merge by timestamp."),
]


def tracked_batches(
    reader: SkeletonReader, summary: StreamSummary, selection: RowSelection | None = None
) -> Iterator[pa.RecordBatch]:
    """The reader's batches (only the rows ``selection`` keeps), folded into ``summary`` and
    shown on a progress bar (bytes)."""
    total = reader.path.stat().st_size if reader.path.is_file() else 0
    batches = reader.batches() if selection is None else selection.apply(reader.batches(),
                                                                        reader.report)  # fmt: skip
    with progress(f"reading {reader.path.name}", total, unit="bytes") as update:
        for batch in batches:
            summary.add(batch)
            update(reader.position())
            yield batch


@reports_errors
def convert_command(
    input: Annotated[Path, typer.Argument(help="Capture file to convert.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Arrow IPC file to write.")],
    format: FormatOption = None,
    source: SourceOption = None,
    orientations: OrientationsOption = None,
    units: UnitsOption = None,
    topic: TopicOption = None,
    mapping: MappingOption = None,
    fixed_frame: FixedFrameOption = None,
    start: Annotated[
        str | None,
        typer.Option(
            help="Keep rows from here: seconds from the first timestamp, or NNNns absolute."
        ),
    ] = None,
    end: Annotated[
        str | None,
        typer.Option(help="Keep rows before here (same units as --start)."),
    ] = None,
    body: Annotated[int | None, typer.Option(help="Keep only this body id.")] = None,
    allow_truncated: AllowTruncatedFlag = False,
    max_extent: MaxExtentOption = 50.0,
    json_out: JsonFlag = False,
) -> None:
    """Convert a capture file into kinlog's Arrow schema (written atomically)."""
    from converters.arrow_file import write_arrow
    from converters.registry import open_reader
    from kinlog.io.select import RowSelection, parse_time
    from kinlog.io.summary import StreamSummary

    selection = RowSelection(
        None if start is None else parse_time(start, "--start"),
        None if end is None else parse_time(end, "--end"),
        body,
    )
    options = {"orientations": orientations, "units": units, "topic": topic,
               "mapping": mapping, "fixed_frame": fixed_frame,
               "allow_truncated": allow_truncated, "max_extent_m": max_extent}  # fmt: skip
    with open_reader(input, format, source, **options) as reader:
        summary = StreamSummary(source or input.stem, reader.meta)
        if selection.active:
            reader.report.notes.append(selection.note())
        report = write_arrow(output, reader.schema, tracked_batches(reader, summary, selection),
                             reader.report)  # fmt: skip
    print_summaries([(summary, report)], json_out)
    if not json_out:
        dropped = sum(report.dropped.values())
        say(f"wrote {output}: {report.rows} rows from {report.records} records, {dropped} dropped")


@reports_errors
def inspect_command(
    paths: Annotated[list[Path], typer.Argument(help="Capture or kinlog Arrow files.")],
    format: FormatOption = None,
    orientations: OrientationsOption = None,
    allow_truncated: AllowTruncatedFlag = False,
    json_out: JsonFlag = False,
) -> None:
    """Summarise streams or sessions: skeleton, frames, bodies, rate, gaps, tracking per joint.

    A directory is a session: its manifest (reference, fused skeleton, offsets, transforms)
    is summarised with each of its sources. A ROS bag (file or ROS 2 bag directory) lists its
    topics with their types and message counts."""
    from converters.registry import open_reader
    from converters.rosbag import is_bag
    from kinlog.io.summary import StreamSummary

    if len(paths) == 1 and is_bag(paths[0]):
        _inspect_bag(paths[0], json_out)
        return
    if len(paths) == 1 and paths[0].is_dir():
        _inspect_session(paths[0], json_out)
        return
    results = []
    for path in paths:
        with open_reader(
            path, format, orientations=orientations, allow_truncated=allow_truncated
        ) as reader:
            summary = StreamSummary(path.stem, reader.meta)
            for _ in tracked_batches(reader, summary):
                pass
            results.append((summary, reader.report))
    print_summaries(results, json_out)


def _inspect_bag(path: Path, json_out: bool) -> None:
    from converters.rosbag import bag_topics

    doc = bag_topics(path)
    if json_out:
        emit_json(doc)
        return
    for topic in doc["topics"]:
        stdout.print(f"{topic['name']}  {topic['type']}  {topic['count']} messages")


def _inspect_session(directory: Path, json_out: bool) -> None:
    from converters.arrow_file import ArrowReader
    from kinlog.io.summary import StreamSummary, inspect_json
    from kinlog.session.directory import open_session, session_summary

    session = open_session(directory)
    results = []
    for spec in session.manifest.sources:
        with ArrowReader(directory / spec.file) as reader:
            summary = StreamSummary(spec.name, reader.meta)
            for _ in tracked_batches(reader, summary):
                pass
            results.append((summary, reader.report))
    doc = inspect_json(results)
    doc["session"] = session_summary(session)
    if json_out:
        emit_json(doc)
        return
    info: dict[str, Any] = doc["session"]  # type: ignore[assignment]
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
    print_summaries(results, json_out=False)


def print_summaries(results: list[tuple[StreamSummary, ConversionReport]], json_out: bool) -> None:
    """The streams' summaries, as JSON on stdout or as one table per source."""
    from kinlog.io.summary import inspect_json

    doc = inspect_json(results)
    if json_out:
        emit_json(doc)
        return
    for src in doc["sources"]:  # type: ignore[attr-defined]
        _print_source(src)
    if doc["dropped"]:
        stdout.print("dropped: " + ", ".join(f"{k}: {v}" for k, v in doc["dropped"].items()))  # type: ignore[attr-defined]


def _print_source(src: dict[str, Any]) -> None:
    from rich.table import Table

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
