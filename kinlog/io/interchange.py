"""A session's skeletons for tools without kinlog: MCAP, OpenSim TRC and C3D.

- :func:`export_mcap`: every source as the session stores it (its own frame and clock, every
  column: lossless, see ``converters.kinlog_mcap``) and the fused stream of a fusion method,
  each as a JSON channel with a Foxglove ``SceneUpdate`` channel beside it; the drawings put
  all streams in the global frame on the session clock, z up.
- :func:`export_trc` and :func:`export_c3d`: the fusion grid, one frame per grid time at the
  grid rate, in mm, in the global frame (the reference sensor's axes): the fused skeleton
  under its plain joint names, and each Kinect as fusion saw it (its frame nearest the grid
  time, its joints mapped into the fused skeleton) under ``<source>:<joint>`` labels, so a
  biomechanics tool gets everything on one clock in one file. A joint with no position is
  missing (TRC: empty cells; C3D: residual -1). Mocap sources are never on the fusion grid and
  stay out; their own file is the better record. Times start at 0 on the first grid frame.

Each export runs the fusion method once. The fused Arrow stream is written by
:func:`fused_outputs`, the one writer ``kinlog fuse`` and every export use.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from itertools import islice
from pathlib import Path

import numpy as np
import pyarrow as pa

from converters.arrow_file import ArrowReader
from converters.errors import ConversionError
from converters.kinlog_mcap import FUSED_STREAM, KinlogMcapWriter, McapStream
from converters.trc import TrcWriter
from fusion import FusionConfig
from kinlog.errors import KinlogError
from kinlog.io.outputs import FusedOutputs
from kinlog.session.directory import Session
from kinlog.session.sync import SyncPlan

# Rows per MCAP write and grid frames per TRC write: bounded memory, negligible overhead.
CHUNK = 1024


def fused_outputs(
    session: Session, fused: Path, diagnostics: Path | None, rate_hz: float
) -> FusedOutputs:
    """The writer of a session's fused stream (and diagnostics), as fuse and export use it."""
    reference = session.source(session.manifest.reference)[0]
    return FusedOutputs(
        fused,
        diagnostics,
        session=session.directory,
        sensors=[s.name for s in session.manifest.kinects],
        skeleton=session.skeleton,
        coordinates=reference.coordinates,
        rate_hz=rate_hz,
    )


@contextmanager
def fused_stream(
    session: Session, method: str = "default", config: FusionConfig | None = None
) -> Iterator[pa.Table]:
    """The fused stream of ``method`` as a memory-mapped kinlog Arrow table, written to a
    temporary file that is removed when the block ends."""
    plan = session.plan()
    with tempfile.TemporaryDirectory(prefix="kinlog-fused-") as tmp:
        path = Path(tmp) / "fused.arrow"
        with fused_outputs(session, path, None, plan.grid.rate_hz) as outputs:
            for frame, (_, result) in enumerate(session.fuse(method, config, plan)):
                outputs.add(frame, result)
        with ArrowReader(path) as reader:
            yield reader.read_all()


def _write_table(writer: KinlogMcapWriter, stream: McapStream, table: pa.Table) -> None:
    for batch in table.to_batches(max_chunksize=CHUNK):
        writer.write(stream, batch)


def export_mcap(
    session: Session, path: Path, method: str = "default", config: FusionConfig | None = None
) -> dict[str, object]:
    """Write every source and the fused stream into the MCAP file ``path``."""
    names = [s.name for s in session.manifest.sources]
    if FUSED_STREAM in names:
        raise KinlogError(
            f"a source is named {FUSED_STREAM!r}, the MCAP name of the fused "
            "stream; rename it in session.toml"
        )
    world = session.source(session.manifest.reference)[0].coordinates
    info = {"session": session.manifest.name, "method": method}
    with KinlogMcapWriter(path, info) as writer:
        for spec in session.manifest.sources:
            _, table = session.source(spec.name)
            stream = writer.add_stream(
                spec.name,
                table.schema,
                to_world=spec.to_global,
                world_coordinates=world,
                clock_offset_ns=spec.clock_offset_ns,
            )
            _write_table(writer, stream, table)
        with fused_stream(session, method, config) as fused:
            stream = writer.add_stream(FUSED_STREAM, fused.schema, world_coordinates=world)
            _write_table(writer, stream, fused)
            fused_frames = fused.num_rows
    return {
        "path": str(path),
        "streams": [*names, FUSED_STREAM],
        "fused_frames": fused_frames,
        "messages": writer.messages,
    }


def grid_labels(session: Session) -> list[str]:
    """Point labels of the TRC and C3D exports: fused joints, then ``<kinect>:<joint>``."""
    joints = session.skeleton.joints
    return [*joints, *(f"{s.name}:{j}" for s in session.manifest.kinects for j in joints)]


def _grid_points(
    session: Session, method: str, config: FusionConfig | None, plan: SyncPlan
) -> Iterator[np.ndarray]:
    """Per grid frame, the (points, 3) positions in metres of :func:`grid_labels`, NaN where a
    joint has none (the fused position is NaN exactly where the joint was never observed)."""
    for group, result in session.fuse(method, config, plan):
        seen = np.where(group.valid[..., None], group.positions, np.nan)
        yield np.concatenate([result.position, seen.reshape(-1, 3)])


def _chunks(items: Iterable[np.ndarray], size: int) -> Iterator[np.ndarray]:
    iterator = iter(items)
    while chunk := list(islice(iterator, size)):
        yield np.stack(chunk)


def _grid_plan(session: Session) -> SyncPlan:
    plan = session.plan()
    if plan.grid.frames == 0:
        raise KinlogError(
            f"{session.directory}: no frames to export (the Kinects hold no rows of the fused body)"
        )
    return plan


def _grid_doc(session: Session, path: Path, plan: SyncPlan, labels: list[str]) -> dict[str, object]:
    reference = session.source(session.manifest.reference)[0]
    return {
        "path": str(path),
        "frames": plan.grid.frames,
        "rate_hz": plan.grid.rate_hz,
        "start_ns": plan.grid.anchor_ns,
        "points": len(labels),
        "units": "mm",
        "coordinates": reference.coordinates,
    }


def export_trc(
    session: Session, path: Path, method: str = "default", config: FusionConfig | None = None
) -> dict[str, object]:
    """Write the fusion grid (fused skeleton and Kinects) as an OpenSim TRC file, streaming."""
    plan = _grid_plan(session)
    labels = grid_labels(session)
    times_s = (plan.grid.times() - plan.grid.anchor_ns) / 1e9
    with TrcWriter(path, labels, plan.grid.rate_hz, plan.grid.frames) as trc:
        for chunk in _chunks(_grid_points(session, method, config, plan), CHUNK):
            trc.write(times_s[trc.written : trc.written + len(chunk)], chunk)
    return _grid_doc(session, path, plan, labels)


def export_c3d(
    session: Session, path: Path, method: str = "default", config: FusionConfig | None = None
) -> dict[str, object]:
    """Write the fusion grid (fused skeleton and Kinects) as a C3D file. ezc3d writes a whole
    file at once, so the grid's points are held in memory (24 bytes per point and frame)."""
    plan = _grid_plan(session)
    labels = grid_labels(session)
    points = np.concatenate(list(_chunks(_grid_points(session, method, config, plan), CHUNK)))
    write_c3d(path, {label: points[:, i] for i, label in enumerate(labels)}, plan.grid.rate_hz)
    return _grid_doc(session, path, plan, labels)


def write_c3d(path: str | Path, points: dict[str, np.ndarray], rate_hz: float = 100.0) -> None:
    """Write points (name -> (F, 3) metres, NaN = missing) as a C3D file in mm, via ezc3d.

    A missing point gets residual -1 and zero coordinates, the C3D convention every reader
    understands. ezc3d appends ``.c3d`` to a name without it and reports no write failure, so
    the file is staged under a ``.c3d`` name beside the target, checked, then moved into place.
    """
    import ezc3d

    path = Path(path)
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate_hz]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(points)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.stack(list(points.values()), axis=1) * 1000.0  # (F, points, 3) mm
    missing = ~np.isfinite(data).all(axis=2)
    xyz1 = np.ones((4, data.shape[1], data.shape[0]))
    xyz1[:3] = np.transpose(np.where(missing[..., None], 0.0, data), (2, 1, 0))
    c3d["data"]["points"] = xyz1
    c3d["data"]["meta_points"] = {"residuals": np.where(missing.T, -1.0, 0.0)[None]}
    try:
        with tempfile.TemporaryDirectory(prefix=f".{path.name}.", dir=path.parent) as tmp:
            staged = Path(tmp) / "points.c3d"
            c3d.write(str(staged))
            if not staged.is_file():
                raise ConversionError(path, "cannot write: ezc3d wrote no file")
            os.replace(staged, path)
    except OSError as err:
        raise ConversionError(path, f"cannot write: {err.strerror or err}") from err
