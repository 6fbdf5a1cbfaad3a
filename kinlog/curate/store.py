"""The curation report on disk: its Parquet schema, part files flushed as items finish (so an
interruption loses only the items in flight), resume by sha256, and the final atomic write."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from converters.arrow_file import atomic_path
from converters.base import file_sha256
from converters.schema import (
    kinlog_version,
)
from converters.skeletons import KINECT_V2
from kinlog.curate.metrics import ERROR_WEIGHT, RULES
from kinlog.errors import KinlogError
from kinlog.session.manifest import MANIFEST_NAME, load_manifest

FLUSH_ITEMS = 32


FLUSH_S = 1.0
"""Finished rows are written as a part file every FLUSH_ITEMS items or FLUSH_S seconds."""


METADATA_KEY = b"kinlog_curate"


def _joint_list() -> pa.DataType:
    return pa.list_(pa.field("joint", pa.float32()), KINECT_V2.n_joints)


REPORT_SCHEMA = pa.schema([
    ("item_id", pa.string()), ("path", pa.string()), ("kind", pa.string()),
    ("source", pa.string()), ("role", pa.string()), ("format", pa.string()),
    ("skeleton", pa.string()), ("sha256", pa.string()), ("size_bytes", pa.int64()),
    ("kinlog_version", pa.string()), ("computed_at", pa.timestamp("us", tz="UTC")),
    ("seconds", pa.float64()), ("error", pa.string()),
    ("rows", pa.int64()), ("frames", pa.int64()), ("duration_s", pa.float64()),
    ("rate_hz", pa.float64()), ("gaps", pa.int64()), ("dropped_frames", pa.int64()),
    ("dropped_share", pa.float64()), ("duplicated_frames", pa.int64()), ("bodies", pa.int64()),
    ("body_id_changes", pa.int64()), ("tracked_share", pa.float64()),
    ("inferred_share", pa.float64()), ("missing_share", pa.float64()),
    ("joint_tracked", _joint_list()), ("joint_inferred", _joint_list()),
    ("joint_missing", _joint_list()), ("bone_cv", pa.float64()), ("jitter_ms2", pa.float64()),
    ("swap_events", pa.int64()), ("disagreement_m", pa.float64()),
    ("mocap_error_cm", pa.float64()), ("rrd", pa.string()), ("notes", pa.list_(pa.string())),
    ("flags", pa.list_(pa.string())), ("duplicate_of", pa.string()), ("badness", pa.float64()),
])  # fmt: skip
"""One row per file item or session source (see the module docstring)."""


def session_sha256(directory: Path) -> tuple[str, int]:
    """The session's sha256 (module docstring) and its bytes: manifest plus listed files."""
    manifest = directory / MANIFEST_NAME
    lines = [f"{MANIFEST_NAME} {file_sha256(manifest)}"]
    size = manifest.stat().st_size
    try:
        sources = load_manifest(directory).sources
    except KinlogError:  # the item's error row says why, when the session is opened
        sources = ()
    for spec in sources:
        path = directory / spec.file
        present = path.is_file()
        lines.append(f"{spec.file} {file_sha256(path) if present else 'missing'}")
        size += path.stat().st_size if present else 0
    return hashlib.sha256("\n".join(lines).encode()).hexdigest(), size


def parts_dir(report: Path) -> Path:
    """Where finished rows are flushed during a run: ``REPORT.parquet.parts/``."""
    return report.with_name(report.name + ".parts")


def _read_rows(path: Path) -> pa.Table:
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise KinlogError(f"{path}: cannot read the existing report: {err}") from err
    if not table.schema.remove_metadata().equals(REPORT_SCHEMA):
        raise KinlogError(f"{path}: not a report of this kinlog's curate (its columns differ); "
                          "remove it or write to another -o")  # fmt: skip
    return table.replace_schema_metadata(None)


def replace_items(base: pa.Table, newer: pa.Table) -> pa.Table:
    """``base`` without the items (paths) that ``newer`` has, then ``newer``'s rows."""
    stale = pc.is_in(base.column("path"), value_set=pc.unique(newer.column("path")))
    return pa.concat_tables([base.filter(pc.invert(stale)), newer])


def load_existing(report: Path) -> pa.Table:
    """Rows of the report and of any parts an interrupted run left, later parts winning."""
    table = REPORT_SCHEMA.empty_table()
    if report.is_file():
        table = _read_rows(report)
    for part in sorted(parts_dir(report).glob("part-*.parquet")):
        table = replace_items(table, _read_rows(part))
    return table


def stored_hashes(table: pa.Table) -> dict[str, str]:
    """Item path -> sha256 of the stored rows (items without one are not done)."""
    paths, hashes = table.column("path").to_pylist(), table.column("sha256").to_pylist()
    return {p: h for p, h in zip(paths, hashes, strict=True) if h is not None}


class PartWriter:
    """Finished rows, flushed into numbered Parquet part files (each written atomically)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.run = time.time_ns()
        self.pending: list[dict[str, Any]] = []
        self.items = 0
        self.tables: list[pa.Table] = []
        self.last_flush = time.monotonic()
        self.first_pending = self.last_flush

    def add(self, rows: list[dict[str, Any]]) -> None:
        """Buffer one item's rows; flush when FLUSH_ITEMS items or FLUSH_S seconds are due."""
        if not self.pending:
            self.first_pending = time.monotonic()
        self.pending.extend(rows)
        self.items += 1
        if self.items >= FLUSH_ITEMS:
            self.flush()
        else:
            self.flush_if_due()

    def flush_if_due(self) -> None:
        """Flush when the oldest buffered item has waited FLUSH_S (a kill then loses at most
        the items in flight and the last second's rows)."""
        if self.pending and time.monotonic() - self.first_pending >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows as the next part file."""
        self.last_flush = time.monotonic()
        if not self.pending:
            return
        table = pa.Table.from_pylist(self.pending, schema=REPORT_SCHEMA)
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.folder / f"part-{self.run}-{len(self.tables):06d}.parquet") as tmp:
            pq.write_table(table, tmp)
        self.tables.append(table)
        self.pending, self.items = [], 0


def finalise(table: pa.Table) -> pa.Table:
    """Sorted by item id, ``duplicate_of``/``duplicate`` from the sha256s across items (the
    first path of a sha256 is the original), and ``badness``."""
    table = table.sort_by("item_id")
    first: dict[str, str] = {}
    for path, sha in sorted(set(zip(table.column("path").to_pylist(),
                                    table.column("sha256").to_pylist(), strict=True)),
                            key=lambda ps: ps[0]):  # fmt: skip
        if sha is not None:
            first.setdefault(sha, path)
    originals = [None if sha is None or first[sha] == path else first[sha] for path, sha in
                 zip(table.column("path").to_pylist(), table.column("sha256").to_pylist(),
                     strict=True)]  # fmt: skip
    flags = [[f for f in row if f != "duplicate"] + (["duplicate"] if original else [])
             for row, original in zip(table.column("flags").to_pylist(), originals,
                                      strict=True)]  # fmt: skip
    tracked = table.column("tracked_share").to_numpy(zero_copy_only=False).astype(np.float64)
    badness = [ERROR_WEIGHT * ("error" in f) + sum(x not in ("error", "companion") for x in f)
               for f in flags]
    badness = np.array(badness) + (1.0 - np.nan_to_num(tracked, nan=1.0))
    for name, values in (("duplicate_of", originals), ("flags", flags), ("badness", badness)):
        index = table.schema.get_field_index(name)
        table = table.set_column(index, REPORT_SCHEMA.field(name),
                                 pa.array(values, REPORT_SCHEMA.field(name).type))  # fmt: skip
    return table


def report_metadata(corpus: Path, skipped: list[str]) -> dict[bytes, bytes]:
    """The Parquet metadata: joint names of the per-joint lists, thresholds, skipped files."""
    doc = {"kinlog_version": kinlog_version(), "corpus": str(corpus),
           "joints": list(KINECT_V2.joints),
           "rules": {r.flag: {"column": r.column, "above": r.above, "threshold": r.threshold,
                              "means": r.means} for r in RULES},
           "skipped": skipped}  # fmt: skip
    return {METADATA_KEY: json.dumps(doc).encode()}


def write_report(table: pa.Table, report: Path, corpus: Path, skipped: list[str]) -> None:
    """The final Parquet report, written atomically, with its metadata."""
    with atomic_path(report) as tmp:
        pq.write_table(table.replace_schema_metadata(report_metadata(corpus, skipped)), tmp)
