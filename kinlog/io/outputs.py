"""kinlog's file outputs beyond converted sources: the fused stream, the diagnostics, and the
one place Parquet is written (``kinlog fuse`` and ``kinlog export --parquet`` both use it).

Everything is written while fusion streams, a chunk of frames at a time, to temporary files
that replace their targets only when the whole session has gone through.

The fused stream is a kinlog Arrow file like any converted one (source ``fused``, the
session's fused skeleton, the reference's coordinates), so ``kinlog inspect`` and every
reader take it. Its tracking state says what backs each joint: 2 fused from observations
this frame, 1 predicted only (no sensor saw it), 0 never observed yet (NaN position).

The fused stream goes to Arrow IPC (``.arrow``) or Parquet (``.parquet``, by suffix), with the
same schema and metadata; Parquet carries the conversion report as key-value metadata
(``kinlog_report``) instead of a trailing batch. A source copied to Parquet keeps its schema
and metadata too, so ``pyarrow.parquet.read_table`` gives the same table as the Arrow file.

The diagnostics table has one row per grid frame: ``frame``, ``t_ns``, ``dt_s``, then every
per-(sensor, joint) intermediate as ``S x J`` nested fixed-size lists (``d2``, ``likelihood``,
``vote``, ``likelihood_noise``, ``noise``) and every per-joint one as ``J`` lists (``fast``,
``fused_noise``, ``position_variance``, ``velocity_variance``, ``reinitialised``;
``fused_measurement``, ``innovation``, ``position``, ``velocity`` as ``J x 3``). Sensor and
joint names are in the Parquet schema metadata (``kinlog`` key, JSON).
"""

from __future__ import annotations

import hashlib
import json
from contextlib import ExitStack
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

from converters.arrow_file import REPORT_KEY, atomic_path
from converters.base import ConversionReport
from converters.schema import (
    INFERRED,
    NOT_TRACKED,
    TRACKED,
    StreamMeta,
    build_batch,
    fixed_list_array,
    make_schema,
)
from converters.skeletons import SkeletonModel
from fusion import BlockResult, StepResult
from kinlog.session.blocks import RowQueue, finite_xyz

FUSED_SOURCE = "fused"
PER_SENSOR = ("d2", "likelihood", "vote", "likelihood_noise", "noise")
PER_JOINT = ("fast", "fused_noise", "position_variance", "velocity_variance", "reinitialised")
PER_JOINT_XYZ = ("fused_measurement", "innovation", "position", "velocity")
_DTYPES = {"vote": pa.int8(), "fast": pa.bool_(), "reinitialised": pa.bool_()}
_KEPT = ("t_ns", "dt_s", *PER_SENSOR, *PER_JOINT, *PER_JOINT_XYZ)
"""The result fields the fused stream and the diagnostics are written from."""
CHUNK = 1024


def _nested(value_type: pa.DataType, *sizes: int) -> pa.DataType:
    for size in reversed(sizes):
        value_type = pa.list_(pa.field("item", value_type, nullable=False), size)
    return value_type


def diagnostics_schema(sensors: list[str], skeleton: SkeletonModel) -> pa.Schema:
    """The diagnostics Parquet schema for these sensors and joints."""
    s, j = len(sensors), skeleton.n_joints
    fields = [pa.field("frame", pa.int64()), pa.field("t_ns", pa.int64()),
              pa.field("dt_s", pa.float64())]  # fmt: skip
    fields += [pa.field(n, _nested(_DTYPES.get(n, pa.float64()), s, j)) for n in PER_SENSOR]
    fields += [pa.field(n, _nested(_DTYPES.get(n, pa.float64()), j)) for n in PER_JOINT]
    fields += [pa.field(n, _nested(pa.float64(), j, 3)) for n in PER_JOINT_XYZ]
    doc = {"sensors": sensors, "joints": list(skeleton.joints), "skeleton": skeleton.name}
    return pa.schema(fields, metadata={b"kinlog": json.dumps(doc).encode()})


def fused_tracking(position: np.ndarray, fused_measurement: np.ndarray) -> np.ndarray:
    """(..., J) tracking state of the fused joints from a result's ``position`` and
    ``fused_measurement`` (..., J, 3): 2 (TRACKED) fused, observed this frame; 1 (INFERRED)
    predicted only, no observation this frame (with ``default``'s skeleton-aware coasting:
    within ``coast_horizon_s`` of the last observation, kept at bone length from its
    parent); 0 (NOT_TRACKED) no estimate (never observed, or past the coasting horizon)."""
    state = np.where(finite_xyz(position), INFERRED, NOT_TRACKED)
    return np.where(finite_xyz(fused_measurement), TRACKED, state).astype(np.uint8)


class FusedOutputs:
    """Writes the fused Arrow stream and, optionally, the diagnostics Parquet, in chunks."""

    def __init__(self, fused_path: Path, diagnostics_path: Path | None, *, session: Path,
                 sensors: list[str], skeleton: SkeletonModel, coordinates: str,
                 rate_hz: float) -> None:  # fmt: skip
        manifest = (session / "session.toml").read_bytes()
        self.meta = StreamMeta(
            skeleton=skeleton, coordinates=coordinates, source_format="kinlog_fused",
            source_file=str(session), source_sha256=hashlib.sha256(manifest).hexdigest(),
            converter="kinlog.outputs.FusedOutputs", rate_hz=rate_hz,
        )  # fmt: skip
        self.schema = make_schema(self.meta)
        self.diag_schema = diagnostics_schema(sensors, skeleton)
        self.paths = (fused_path, diagnostics_path)
        self.report = ConversionReport()
        self._pending = RowQueue()
        self._stack = ExitStack()

    def __enter__(self) -> Self:
        fused_path, diag_path = self.paths
        self.parquet = fused_path.suffix.lower() == ".parquet"
        if self.parquet:
            self._fused = parquet_writer(self._stack, fused_path, self.schema)
        else:
            tmp = self._stack.enter_context(atomic_path(fused_path))
            self._fused = self._stack.enter_context(ipc.new_file(tmp, self.schema))
        self._diag = None
        if diag_path is not None:
            self._diag = parquet_writer(self._stack, diag_path, self.diag_schema)
        return self

    def add_block(self, start: int, out: BlockResult) -> None:
        """Queue the results of grid frames ``start .. start + n``; every full chunk is
        written."""
        frames = np.arange(start, start + out.n_frames, dtype=np.int64)
        self._pending.put({"frame": frames} | {name: getattr(out, name) for name in _KEPT})
        while len(self._pending) >= CHUNK:
            self._write(self._pending.take(CHUNK))

    def add(self, frame: int, result: StepResult) -> None:
        """Queue one frame's result; a full chunk is written."""
        row = {name: np.asarray(getattr(result, name))[None] for name in _KEPT}
        self._pending.put({"frame": np.array([frame], dtype=np.int64)} | row)
        while len(self._pending) >= CHUNK:
            self._write(self._pending.take(CHUNK))

    def _write(self, chunk: dict[str, np.ndarray]) -> None:
        """One batch of the fused stream (and of the diagnostics) from a chunk of frames."""
        frames = chunk["frame"]
        t_ns = chunk["t_ns"].astype(np.int64)
        self._last = build_batch(
            self.schema, FUSED_SOURCE, frame=frames, device_timestamp_ns=t_ns,
            body_id=np.zeros(len(frames), dtype=np.int64),
            positions=chunk["position"],
            tracking_state=fused_tracking(chunk["position"], chunk["fused_measurement"]),
        )  # fmt: skip
        self._fused.write_batch(self._last)
        self.report.records += len(frames)
        self.report.rows += len(frames)
        if self._diag is not None:
            self._diag.write_batch(self._diagnostics_batch(frames, t_ns, chunk))

    def _diagnostics_batch(self, frames: np.ndarray, t_ns: np.ndarray,
                           chunk: dict[str, np.ndarray]) -> pa.RecordBatch:  # fmt: skip
        columns: list[pa.Array] = [pa.array(frames), pa.array(t_ns),
                                   pa.array(chunk["dt_s"], pa.float64())]  # fmt: skip
        for field in self.diag_schema.names[3:]:
            columns.append(fixed_list_array(chunk[field], self.diag_schema.field(field).type))
        return pa.RecordBatch.from_arrays(columns, schema=self.diag_schema)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        if exc is None:
            if len(self._pending):
                self._write(self._pending.take())
            stored = json.dumps(self.report.to_dict())
            if self.parquet:
                self._fused.add_key_value_metadata({REPORT_KEY.decode(): stored})
            elif self.report.rows:
                self._fused.write_batch(self._last.slice(0, 0),
                                        custom_metadata={REPORT_KEY: stored})  # fmt: skip
        self._stack.__exit__(exc_type, exc, tb)


def parquet_writer(stack: ExitStack, path: Path, schema: pa.Schema) -> pq.ParquetWriter:
    """A Parquet writer on a temporary file that becomes ``path`` when ``stack`` closes
    without error (and vanishes otherwise)."""
    tmp = stack.enter_context(atomic_path(path))
    return stack.enter_context(pq.ParquetWriter(tmp, schema))


def table_to_parquet(table: pa.Table, path: Path, rows_per_group: int = 65536) -> None:
    """Copy a (memory-mapped) table into Parquet a row group at a time, schema and metadata
    kept."""
    with ExitStack() as stack:
        writer = parquet_writer(stack, path, table.schema)
        for batch in table.to_batches(max_chunksize=rows_per_group):
            writer.write_batch(batch)
