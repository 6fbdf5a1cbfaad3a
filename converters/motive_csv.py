"""OptiTrack Motive CSV exports (format 1.2x): markers, rigid bodies and skeleton bones.

Layout (``shared/data/README.md``): row 1 is key/value metadata (Format Version, Export Frame
Rate, Length Units, Rotation Type, ...); then rows labelled in their second cell ``Type``,
``Name``, ``ID`` and (newer versions) ``Parent``; a row with an empty label naming each
column's field (Position, Rotation, Mean Marker Error, Marker Quality); the axis row
``Frame,Time (Seconds),X,Y,Z,...``; then one row per frame. Rows are found by label, not by
line number. An empty cell is an occluded value.

Every entity with a position (marker, rigid body, rigid-body marker, bone, bone marker)
becomes a joint of the stream, named as in the file (prefixed with its type where two
entities share a name). Quaternion rotations become ``orientations`` (w, x, y, z); Euler
rotations, whose axis conventions vary between Motive versions, are kept as exported in
``extra.rotation_euler_deg``; mean marker error and marker quality go to ``extra`` too.
Times are frame / export rate: the exported seconds are rounded to the millisecond.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from converters.base import RowTextReader, describe_file, number_cells, split_cells
from converters.bounds import TIMESTAMP_LIMIT_NS, float_ns
from converters.schema import (
    NOT_TRACKED,
    TRACKED,
    build_batch,
    fixed_list_array,
    make_schema,
)
from converters.skeletons import model_from_names

FORMAT = "motive_csv"
UNITS_M = {"millimeters": 1e-3, "centimeters": 1e-2, "meters": 1.0}
_LABELS = ("Type", "Name", "ID", "Parent")
_EXTRA_FIELDS = {"Mean Marker Error": "mean_marker_error", "Marker Quality": "marker_quality"}


def sniff(head: str) -> bool:
    """True when the first cell reads ``Format Version`` and a ``Type`` row (or, in an
    export without assets, the ``Frame,Time`` row) follows: the reader then says what is
    missing rather than detection calling it another format."""
    return head.startswith("Format Version,") and ("\n,Type," in head or "\nFrame,Time" in head)


@dataclass
class _Entity:
    """One joint of the stream: where its columns are."""

    kind: str
    name: str
    parent: str = ""
    position: dict[str, int] = field(default_factory=dict)
    rotation: dict[str, int] = field(default_factory=dict)
    scalars: dict[str, int] = field(default_factory=dict)


class MotiveCsvReader(RowTextReader):
    """Reads a Motive CSV export into the common schema, a batch of frames at a time."""

    def _open(self) -> None:
        self.info = self._metadata_row()
        rows = self._label_rows()
        self.entities = _entities(self, rows)
        if not self.entities:
            raise self.error(
                "the export has no position columns (markers, rigid bodies or "
                "bones): export with positions enabled"
            )
        self.scale = self._units()
        self.rate_hz = self._rate()
        self.expected = self._expected_frames()
        self.quaternion = self.info.get("Rotation Type", "Quaternion") == "Quaternion"
        names = _unique_names(self.entities)
        bones = [(names[i], names[j]) for i, j in _bone_pairs(self.entities)]
        model = model_from_names(
            f"motive:{self.info.get('Take Name', self.path.stem)}", names, bones
        )
        self.meta = describe_file(self, model, "motive_y_up", FORMAT, self.rate_hz)
        self.extra_type = self._extra_type(len(names))
        has_rotation = self.quaternion and any(e.rotation for e in self.entities)
        self.schema = make_schema(self.meta, orientations=has_rotation, extra=self.extra_type)

    def _metadata_row(self) -> dict[str, str]:
        first = self.readline()
        if first is None or not first.startswith("Format Version,"):
            raise self.error("not a Motive CSV export (row 1 must start with 'Format Version')", 1)
        cells = first.split(",")
        return {cells[i].strip(): cells[i + 1].strip() for i in range(0, len(cells) - 1, 2)}

    def _label_rows(self) -> dict[str, list[str]]:
        """Rows by label up to and including the axis row (label ``axis``)."""
        rows: dict[str, list[str]] = {}
        while True:
            line = self.readline()
            if line is None:
                raise self.error("file ends before the 'Frame,Time' header row", self.line_no + 1)
            cells = [c.strip().strip('"') for c in line.split(",")]
            if cells[0] == "Frame":
                rows["axis"] = cells
                self.n_fields = len(cells)
                return rows
            if len(cells) < 2:
                continue  # the blank row after the metadata
            rows[cells[1] if cells[1] in _LABELS else "field"] = cells

    def _expected_frames(self) -> int | None:
        """``Total Exported Frames`` from the header, when it states one."""
        raw = self.info.get("Total Exported Frames")
        if raw is None or raw == "":
            return None
        try:
            value = int(raw)
        except ValueError:
            raise self.error(f"Total Exported Frames {raw!r} is not a whole number", 1) from None
        if value < 0:
            raise self.error(f"Total Exported Frames {value} is negative", 1)
        return value

    def _units(self) -> float:
        units = self.info.get("Length Units")
        if units is None:
            self.report.notes.append("no 'Length Units' in the header: read as metres")
            return 1.0
        try:
            return UNITS_M[units.lower()]
        except KeyError:
            raise self.error(f"unknown Length Units {units!r}", 1) from None

    def _rate(self) -> float:
        raw = self.info.get("Export Frame Rate") or self.info.get("Capture Frame Rate")
        try:
            rate = float(raw) if raw is not None else float("nan")
        except ValueError:
            rate = float("nan")
        if not rate > 0:
            raise self.error(f"no usable Export Frame Rate in the header ({raw!r})", 1)
        return rate

    def _extra_type(self, n: int) -> pa.StructType:
        def per_joint(width: int) -> pa.DataType:
            value = pa.field("v", pa.float32(), nullable=False)
            inner = pa.list_(value, width) if width > 1 else pa.float32()
            return pa.list_(pa.field("joint", inner, nullable=False), n)

        fields = [pa.field(name, per_joint(1), nullable=False) for name in _EXTRA_FIELDS.values()]
        if not self.quaternion:
            fields.append(pa.field("rotation_euler_deg", per_joint(3), nullable=False))
        return pa.struct(fields)

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """Batches of ``batch_rows`` frames; empty cells become missing joints.

        The header's ``Total Exported Frames`` says how many rows follow: fewer is a
        truncated export (refused, or with ``allow_truncated`` its complete rows converted),
        and a cut last row is never converted (its empty cells would read as occluded)."""
        for lines, numbers in self.line_chunks():
            partial = self.partial_row is not None and numbers[-1:] == [self.partial_row]
            if partial and (self.expected is None or self.report.records < self.expected):
                self.drop_partial(lines, numbers, self._missing() + 1, self.expected)
                self._noted = True
            if not lines:
                continue
            values = self._values(lines, numbers)
            frames = self._frames(values[:, 0], numbers)
            self.report.rows += len(lines)
            yield self._batch(values, frames)
        if self.expected is not None and self.report.records < self.expected and not self._noted:
            self.truncated(
                f"file ends after {self.report.records} of the {self.expected} frames "
                "its header announces (Total Exported Frames)",
                self._missing(),
                f"line {self.line_no + 1}",
            )

    _noted = False

    def _missing(self) -> int:
        return max((self.expected or 0) - self.report.records, 0)

    def _values(self, lines: list[str], numbers: list[int]) -> np.ndarray:
        """The chunk as floats, NaN for empty cells; short rows padded (trailing empties).

        Arrow splits the rows at the commas and parses the cells in C++
        (:func:`~converters.base.number_cells`, empty cells NaN); a row with more cells
        than the header, or a cell that is not a number, is named by line."""
        cells = split_cells(lines, ",")
        counts = pc.list_value_length(cells).to_numpy(zero_copy_only=False)
        over = np.flatnonzero(counts > self.n_fields)
        if over.size:
            raise self.error(f"expected {self.n_fields} fields, found {counts[over[0]]}",
                             numbers[over[0]])  # fmt: skip
        flat = number_cells(pc.list_flatten(cells), empty_nan=True)
        if flat is None:
            raise self._bad_cell(lines, numbers)
        if (counts == self.n_fields).all():
            return flat.reshape(len(lines), self.n_fields)
        values = np.full((len(lines), self.n_fields), np.nan)
        rows = np.repeat(np.arange(len(lines)), counts)
        starts = np.cumsum(counts) - counts
        values[rows, np.arange(len(flat)) - np.repeat(starts, counts)] = flat
        return values

    def _bad_cell(self, lines: list[str], numbers: list[int]) -> Exception:
        for line, number in zip(lines, numbers, strict=True):
            for col, cell in enumerate(line.split(","), start=1):
                if cell.strip():
                    try:
                        float(cell)
                    except ValueError:
                        return self.error(f"field {col} is not a number: {cell[:20]!r}", number)
        return self.error("malformed data rows", numbers[0])

    def _frames(self, column: np.ndarray, numbers: list[int]) -> np.ndarray:
        bad = np.flatnonzero(~(np.abs(column) <= TIMESTAMP_LIMIT_NS) | (column != np.round(column)))
        if bad.size:
            raise self.error(
                f"frame number {column[bad[0]]!r} is not an integer within +-2**62",
                numbers[bad[0]],
            )
        return column.astype(np.int64)

    def _batch(self, values: np.ndarray, frames: np.ndarray) -> pa.RecordBatch:
        n, joints = len(frames), len(self.entities)
        positions = np.full((n, joints, 3), np.nan)
        quats = np.full((n, joints, 4), np.nan)
        euler = np.full((n, joints, 3), np.nan)
        scalars = {name: np.full((n, joints), np.nan) for name in _EXTRA_FIELDS.values()}
        for j, entity in enumerate(self.entities):
            for a, axis in enumerate("XYZ"):
                if axis in entity.position:
                    positions[:, j, a] = values[:, entity.position[axis]] * self.scale
            if self.quaternion and len(entity.rotation) == 4:
                quats[:, j] = values[:, [entity.rotation[k] for k in "WXYZ"]]
            elif entity.rotation:
                euler[:, j] = values[:, [entity.rotation.get(k, 0) for k in "XYZ"]]
            for name, col in entity.scalars.items():
                scalars[name][:, j] = values[:, col]
        present = np.isfinite(positions).all(axis=2)
        extra = [fixed_list_array(scalars.get(f.name, euler), f.type) for f in self.extra_type]
        return build_batch(
            self.schema,
            self.source,
            frame=frames,
            device_timestamp_ns=float_ns(frames * (1e9 / self.rate_hz), "frame time", self.path),
            body_id=np.zeros(n, dtype=np.int64),
            positions=positions,
            tracking_state=np.where(present, TRACKED, NOT_TRACKED),
            orientations=quats if "orientations" in self.schema.names else None,
            extra=pa.StructArray.from_arrays(extra, fields=list(self.extra_type)),
        )


def _entities(reader: MotiveCsvReader, rows: dict[str, list[str]]) -> list[_Entity]:
    """Group the data columns by (type, name) into entities, in column order."""
    if "Type" not in rows and len([c for c in rows["axis"] if c]) <= 2:
        raise reader.error(
            "the export holds no assets (no marker, rigid body or skeleton columns, only "
            "Frame and Time): export again from Motive with markers, rigid bodies or "
            "skeletons enabled"
        )
    for label in ("Type", "Name", "field"):
        if label not in rows:
            raise reader.error(f"header has no {label!r} row (is this a Motive export?)")
    width = len(rows["axis"])
    cell = {label: row + [""] * (width - len(row)) for label, row in rows.items()}
    found: dict[tuple[str, str], _Entity] = {}
    for col in range(2, width):
        kind, name = cell["Type"][col], cell["Name"][col]
        if not kind and not name:
            continue
        entity = found.setdefault((kind, name), _Entity(kind, name))
        entity.parent = cell.get("Parent", [""] * width)[col] or entity.parent
        what, axis = cell["field"][col], cell["axis"][col]
        if what == "Position" and axis in "XYZ":
            entity.position[axis] = col
        elif what == "Rotation" and axis in "XYZW":
            entity.rotation[axis] = col
        elif what in _EXTRA_FIELDS:
            entity.scalars[_EXTRA_FIELDS[what]] = col
    return [e for e in found.values() if len(e.position) == 3]


def _unique_names(entities: list[_Entity]) -> list[str]:
    """Names as in the file, prefixed with the type where two entities share one."""
    plain = [e.name for e in entities]
    return [f"{e.kind}:{e.name}" if plain.count(e.name) > 1 else e.name for e in entities]


def _bone_pairs(entities: list[_Entity]) -> list[tuple[int, int]]:
    """(parent, child) index pairs from the Parent row, where both are in the stream."""
    index = {e.name: i for i, e in enumerate(entities)}
    return [(index[e.parent], i) for i, e in enumerate(entities) if e.parent in index]
