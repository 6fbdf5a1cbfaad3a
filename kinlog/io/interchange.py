"""A session's skeletons for tools without kinlog: MCAP, OpenSim TRC and C3D.

- :func:`export_mcap`: every source as the session stores it (its own frame and clock, every
  column: lossless, see ``converters.kinlog_mcap``) and the fused stream of a fusion method,
  each as a JSON channel with a Foxglove ``SceneUpdate`` channel beside it; the drawings put
  all streams on the session clock in ``kinlog_world``: the lab frame on the floor, z up (or
  with ``frame="camera"`` the global frame turned z up), with a ``foxglove.FrameTransform``
  for every sensor's frame and for the global frame (``kinlog_global``).
- :func:`export_trc` and :func:`export_c3d`: the fusion grid, one frame per grid time at the
  grid rate, in mm, by default in the lab frame on the floor (TRC y up as OpenSim expects,
  C3D z up; ``frame="camera"``: the global frame, the reference sensor's axes, see
  ``kinlog.io.frames``), the frame named in the file (TRC: a fifth field of the first header
  line, which OpenSim keeps as the header text and Pose2Sim skips; C3D: the parameters
  ``KINLOG:COORDINATES`` and ``KINLOG:FRAME``, which kinlog's C3D reader reads back): the
  fused skeleton under its plain joint names, and each Kinect as fusion saw it (its frame
  nearest the grid time, its joints mapped into the fused skeleton) under
  ``<source>:<joint>`` labels, so a biomechanics tool gets everything on one clock in one
  file. A joint with no position is missing (TRC: empty cells; C3D: residual -1). Mocap
  sources are never on the fusion grid and stay out; their own file is the better record.
  Times start at 0 on the first grid frame.

Each export runs the fusion method once. The fused Arrow stream is written by
:func:`fused_outputs`, the one writer ``kinlog fuse`` and every export use.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from converters.arrow_file import ArrowReader
from converters.errors import ConversionError
from converters.kinlog_mcap import (
    FUSED_STREAM,
    SCENE_FRAME,
    KinlogMcapWriter,
    McapStream,
    z_up,
)
from converters.skeletons import AZURE_TO_KINECT_V2, KINECT_V2
from converters.trc import TrcWriter
from fusion import FusionConfig
from kinlog.errors import KinlogError
from kinlog.io.frames import OutputFrame, output_frame
from kinlog.io.outputs import FusedOutputs
from kinlog.session.directory import Session
from kinlog.session.sync import SyncPlan

# Rows per MCAP write and grid frames per TRC write: bounded memory, negligible overhead.
CHUNK = 1024
GLOBAL_FRAME = "kinlog_global"
"""The session's global frame (the reference sensor's axes) in the MCAP and ROS 2 exports."""
Z_UP = "lab_z_up"
"""A z-up convention (x forward, y left, z up): the drawings' frame needs no further turn."""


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
            for block in session.run(method, config, plan):
                outputs.add_block(block.start, block.arrays[method])
        with ArrowReader(path) as reader:
            yield reader.read_all()


def _write_table(writer: KinlogMcapWriter, stream: McapStream, table: pa.Table) -> None:
    for batch in table.to_batches(max_chunksize=CHUNK):
        writer.write(stream, batch)


def scene_transforms(session: Session, where: OutputFrame) -> dict[str, np.ndarray]:
    """Where every frame sits in the drawing frame (``kinlog_world``, z up): per source its
    sensor frame (4x4 sensor -> world), and ``kinlog_global``, the session's global frame.

    In the lab frame the world is ``where`` (on the floor, z up); in the camera frame it is
    the global frame turned z up by the reference's convention, as the drawings always were.
    """
    if where.on_floor or where.name.endswith("_z_up"):
        world_from_global = where.transform
    else:
        world_from_global = np.eye(4)
        world_from_global[:3, :3] = z_up(where.name)
    poses = {GLOBAL_FRAME: world_from_global}
    for spec in session.manifest.sources:
        poses[spec.name] = world_from_global @ spec.to_global
    return poses


def session_start_ns(session: Session) -> int:
    """The earliest row of any source on the session clock, ns (0 for an empty session)."""
    starts = []
    for spec in session.manifest.sources:
        times = session.source(spec.name)[1].column("timestamp_ns")
        if len(times):
            starts.append(int(pc.min(times).as_py()) + spec.clock_offset_ns)
    return min(starts, default=0)


def export_mcap(
    session: Session,
    path: Path,
    method: str = "default",
    config: FusionConfig | None = None,
    frame: str = "lab",
) -> dict[str, object]:
    """Write every source and the fused stream into the MCAP file ``path``: their rows as
    stored (lossless JSON), their drawings (``foxglove.SceneUpdate``) in ``frame`` turned z
    up (``lab``: on the floor), and a ``foxglove.FrameTransform`` per sensor and for the
    session's global frame at the session's start."""
    names = [s.name for s in session.manifest.sources]
    if FUSED_STREAM in names or GLOBAL_FRAME in names or SCENE_FRAME in names:
        raise KinlogError(
            f"a source is named {FUSED_STREAM!r}, {GLOBAL_FRAME!r} or {SCENE_FRAME!r}, names "
            "the MCAP export uses itself; rename it in session.toml"
        )
    where = output_frame(session, frame, z_up=True)
    poses = scene_transforms(session, where)
    info = {"session": session.manifest.name, "method": method, "frame": where.name}
    with KinlogMcapWriter(path, info) as writer:
        transforms = [(SCENE_FRAME, child, pose) for child, pose in poses.items()]
        writer.write_transforms(transforms, session_start_ns(session))
        for spec in session.manifest.sources:
            _, table = session.source(spec.name)
            stream = writer.add_stream(
                spec.name,
                table.schema,
                to_world=poses[spec.name],
                world_coordinates=Z_UP,
                clock_offset_ns=spec.clock_offset_ns,
            )
            _write_table(writer, stream, table)
        with fused_stream(session, method, config) as fused:
            stream = writer.add_stream(
                FUSED_STREAM, fused.schema, to_world=poses[GLOBAL_FRAME], world_coordinates=Z_UP
            )
            _write_table(writer, stream, fused)
            fused_frames = fused.num_rows
    return {
        "path": str(path),
        "streams": [*names, FUSED_STREAM],
        "fused_frames": fused_frames,
        "messages": writer.messages,
        "transforms": len(transforms),
        **where.to_dict(),
    }


MARKER_SETS = ("kinect", "halpe26")
"""Names of the fused points in TRC and C3D: the Kinect SDK's joint names, or Pose2Sim's."""
HALPE26_FROM_KINECT_V2: dict[str, str] = {
    "Hip": "SpineBase", "RHip": "HipRight", "RKnee": "KneeRight", "RAnkle": "AnkleRight",
    "RBigToe": "FootRight", "LHip": "HipLeft", "LKnee": "KneeLeft", "LAnkle": "AnkleLeft",
    "LBigToe": "FootLeft", "Neck": "SpineShoulder", "Head": "Head",
    "RShoulder": "ShoulderRight", "RElbow": "ElbowRight", "RWrist": "WristRight",
    "LShoulder": "ShoulderLeft", "LElbow": "ElbowLeft", "LWrist": "WristLeft",
}  # fmt: skip
"""Pose2Sim's HALPE_26 marker (``Model_Pose2Sim_Halpe26.osim`` and its IK setup) fed by each
Kinect v2 joint. OpenSim ships no Kinect model and Pose2Sim has no Kinect skeleton, so this is
the nearest one: 17 of the 26 markers. Approximations: HALPE's Neck (between the shoulders)
is Kinect's SpineShoulder, its Head (top of the head) Kinect's Head (the head's centre, a few
cm lower), its BigToe Kinect's Foot (the forefoot); Nose, SmallToe and Heel have no Kinect
joint and are absent. Joints without a HALPE marker keep their Kinect names, except Kinect's
own Neck (HALPE's Neck is SpineShoulder), which becomes ``KinectNeck``."""


def grid_labels(session: Session, markers: str = "kinect") -> list[str]:
    """Point labels of the TRC and C3D exports: fused joints (under ``markers``' names, see
    :data:`MARKER_SETS`), then ``<kinect>:<joint>`` under the Kinect names."""
    if markers not in MARKER_SETS:
        raise KinlogError(f"unknown marker set {markers!r}; give one of {', '.join(MARKER_SETS)}")
    joints = session.skeleton.joints
    fused = list(joints)
    if markers == "halpe26":
        # the fused joint of each Kinect v2 name: itself, or its k4abt counterpart
        to_fused = (
            {v2: v2 for v2 in KINECT_V2.joints}
            if session.skeleton.name == KINECT_V2.name
            else dict(AZURE_TO_KINECT_V2)
        )
        rename = {to_fused[v2]: halpe for halpe, v2 in HALPE26_FROM_KINECT_V2.items()}
        taken = set(rename.values())
        fused = [rename.get(j, f"Kinect{j}" if j in taken else j) for j in joints]
    return [*fused, *(f"{s.name}:{j}" for s in session.manifest.kinects for j in joints)]


def _grid_points(
    session: Session,
    method: str,
    config: FusionConfig | None,
    plan: SyncPlan,
    where: OutputFrame | None = None,
) -> Iterator[np.ndarray]:
    """Per block of grid frames, the (frames, points, 3) positions in metres of
    :func:`grid_labels` in the frame ``where`` (default: the global frame), NaN where a joint
    has none (the fused position is NaN exactly where the joint was never observed)."""
    for block in session.run(method, config, plan):
        obs = block.observations
        seen = np.where(obs.valid[..., None], obs.positions, np.nan)
        fused = block.arrays[method].position
        points = np.concatenate([fused, seen.reshape(len(block), -1, 3)], axis=1)
        yield points if where is None else where.apply(points)


def _grid_plan(session: Session) -> SyncPlan:
    plan = session.plan()
    if plan.grid.frames == 0:
        raise KinlogError(
            f"{session.directory}: no frames to export (the Kinects hold no rows of the fused body)"
        )
    return plan


def _grid_doc(
    path: Path, plan: SyncPlan, labels: list[str], where: OutputFrame
) -> dict[str, object]:
    return {
        "path": str(path),
        "frames": plan.grid.frames,
        "rate_hz": plan.grid.rate_hz,
        "start_ns": plan.grid.anchor_ns,
        "points": len(labels),
        "units": "mm",
        **where.to_dict(),
    }


def export_trc(
    session: Session,
    path: Path,
    method: str = "default",
    config: FusionConfig | None = None,
    frame: str = "lab",
    markers: str = "kinect",
) -> dict[str, object]:
    """Write the fusion grid (fused skeleton and Kinects) as an OpenSim TRC file, streaming,
    in ``frame`` (``lab``: y up on the floor; ``camera``: the global frame)."""
    plan = _grid_plan(session)
    labels = grid_labels(session, markers)
    where = output_frame(session, frame, z_up=False)
    times_s = (plan.grid.times() - plan.grid.anchor_ns) / 1e9
    comment = f"kinlog frame {where.name}: {where.note}"
    with TrcWriter(path, labels, plan.grid.rate_hz, plan.grid.frames, comment=comment) as trc:
        for chunk in _grid_points(session, method, config, plan, where):
            trc.write(times_s[trc.written : trc.written + len(chunk)], chunk)
    return _grid_doc(path, plan, labels, where)


def export_c3d(
    session: Session,
    path: Path,
    method: str = "default",
    config: FusionConfig | None = None,
    frame: str = "lab",
    markers: str = "kinect",
) -> dict[str, object]:
    """Write the fusion grid (fused skeleton and Kinects) as a C3D file in ``frame``
    (``lab``: z up on the floor; ``camera``: the global frame). ezc3d writes a whole file at
    once, so the grid's points are held in memory (24 bytes per point and frame)."""
    plan = _grid_plan(session)
    labels = grid_labels(session, markers)
    where = output_frame(session, frame, z_up=True)
    points = np.concatenate(list(_grid_points(session, method, config, plan, where)))
    # The C3D reader labels the points with a kinlog convention: a z-up frame (the lab's, or
    # the camera's turned z up without a floor) is lab_z_up; the camera frame keeps its name.
    coordinates = where.name if frame == "camera" else "lab_z_up"
    write_c3d(path, {label: points[:, i] for i, label in enumerate(labels)}, plan.grid.rate_hz,
              coordinates=coordinates, frame=where.name)  # fmt: skip
    return _grid_doc(path, plan, labels, where)


def write_c3d(
    path: str | Path,
    points: dict[str, np.ndarray],
    rate_hz: float = 100.0,
    coordinates: str | None = None,
    frame: str | None = None,
) -> None:
    """Write points (name -> (F, 3) metres, NaN = missing) as a C3D file in mm, via ezc3d.

    ``coordinates`` (a kinlog convention, e.g. ``lab_z_up``) and ``frame`` (the export's
    frame name) go into the parameters ``KINLOG:COORDINATES`` and ``KINLOG:FRAME``; readers
    that do not know the group ignore it, kinlog's C3D reader labels the stream with it.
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
    if coordinates is not None:
        c3d.add_parameter("KINLOG", "COORDINATES", [coordinates])
    if frame is not None:
        c3d.add_parameter("KINLOG", "FRAME", [frame])
    data = np.stack(list(points.values()), axis=1) * 1000.0  # (F, points, 3) mm
    missing = np.asarray(~np.isfinite(data).all(axis=2))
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
