"""``rerun-importer-kinlog``: an external importer, so the Rerun viewer opens capture files.

The viewer (rerun-sdk 0.41) runs every executable on ``PATH`` named ``rerun-importer-*`` with
the file's path and snake_case flags (``--recording_id``, ``--application_id``,
``--entity_path_prefix``, ``--static``, ``--time``, ``--sequence``, ...); an importer writes
the log stream to stdout, or exits with ``rr.EXTERNAL_IMPORTER_INCOMPATIBLE_EXIT_CODE`` (66)
for files it does not read. This one reads anything kinlog's converters read, except MCAP
and RRD (Rerun's own importers take those), and logs each body's skeleton with the layout of
``kinlog record``: the file's first body at ``world/<source>/skeleton``, any other body at
``world/<source>/skeleton/body_<id>`` (streaming: a file's bodies are known only as they
come), the annotation context and view coordinates on ``world``, timelines ``frame`` and
``time`` (a duration from the file's first timestamp, or Unix time for ROS bags).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from converters.errors import ConversionError
from converters.registry import detect

if TYPE_CHECKING:
    import rerun as rr

# The viewer runs this for every file it opens, so a declined file must be fast: numpy,
# Rerun and the layout load only once the file is known to be ours (see `main`).
INCOMPATIBLE_EXIT_CODE = 66
"""``rr.EXTERNAL_IMPORTER_INCOMPATIBLE_EXIT_CODE`` in rerun-sdk 0.41 (checked by a test)."""

# Formats left to Rerun's own importers (it reads .mcap natively; .rrd is its own format).
LEFT_TO_RERUN = (".mcap", ".rrd", ".rbl")
SOURCE_CLASS, SOURCE_COLOR = 1, (230, 25, 75)


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The viewer's flags: snake_case in 0.41, kebab-case accepted too; unknown ones ignored."""
    parser = argparse.ArgumentParser(prog="rerun-importer-kinlog", description=__doc__)
    parser.add_argument("filepath", type=Path)
    for flag in (
        "application_id",
        "opened_application_id",
        "recording_id",
        "opened_recording_id",
        "entity_path_prefix",
    ):
        parser.add_argument(f"--{flag}", f"--{flag.replace('_', '-')}", dest=flag)
    parser.add_argument("--static", "--timeless", action="store_true")
    parser.add_argument("--time", action="append", default=[])
    parser.add_argument("--sequence", action="append", default=[])
    args, _unknown = parser.parse_known_args(argv)
    return args


def importable(path: Path) -> bool:
    """True for a file kinlog's converters read (by content), and not MCAP or RRD."""
    if not path.is_file() or path.suffix.lower() in LEFT_TO_RERUN:
        return False
    try:
        detect(path)
    except ConversionError:
        return False
    return True


def log_file(rec: rr.RecordingStream, path: Path, prefix: str = "") -> int:
    """Log every body of ``path`` as skeletons; returns the rows logged."""
    import numpy as np
    import rerun as rr

    from converters.registry import open_reader
    from converters.schema import positions_array, tracking_array
    from kinlog.record.layout import (
        hide_labels,
        skeleton_class,
        skeleton_columns,
        time_indexes,
        view_coordinates,
    )

    root = f"{prefix.rstrip('/')}/world" if prefix else "world"
    rows = 0
    with open_reader(path) as reader:
        meta = reader.meta
        rec.log(root, view_coordinates(meta.coordinates), static=True)
        rec.log(
            root,
            rr.AnnotationContext(
                [skeleton_class(SOURCE_CLASS, reader.source, SOURCE_COLOR, meta.skeleton)]
            ),
            static=True,
        )
        start: int | None = None
        first_body: int | None = None
        labelled: set[str] = set()
        for batch in reader.batches():
            t_ns = batch.column("timestamp_ns").to_numpy()
            start = int(t_ns[0]) if start is None else start
            frames = batch.column("frame").to_numpy()
            bodies = batch.column("body_id").to_numpy()
            points = positions_array(batch).astype(np.float64)
            present = (tracking_array(batch) > 0) & np.isfinite(points).all(axis=2)
            first_body = int(bodies[0]) if first_body is None else first_body
            for body in np.unique(bodies).tolist():
                mine = bodies == body
                entity = f"{root}/{reader.source}/skeleton"
                if body != first_body:
                    entity += f"/body_{body}"
                if entity not in labelled:  # joint names on hover, not a knot of text
                    hide_labels(rec, entity)
                    labelled.add(entity)
                rec.send_columns(
                    entity,
                    indexes=time_indexes(frames[mine], t_ns[mine], start),
                    columns=skeleton_columns(points[mine], present[mine], SOURCE_CLASS),
                )
            rows += batch.num_rows
    return rows


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``rerun-importer-kinlog``."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if not importable(args.filepath):
        sys.exit(INCOMPATIBLE_EXIT_CODE)
    import rerun as rr

    rec = rr.RecordingStream(args.application_id or "kinlog", recording_id=args.recording_id)
    rec.stdout()
    try:
        log_file(rec, args.filepath, args.entity_path_prefix or "")
    except ConversionError as err:
        print(f"rerun-importer-kinlog: error: {err}", file=sys.stderr)
        sys.exit(1)
    finally:
        rec.flush()
        rec.disconnect()
