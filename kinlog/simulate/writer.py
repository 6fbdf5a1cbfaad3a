"""Writing a simulated session: the Kinects' Arrow files, the mocap, the manifest and
``truth/`` (see ``kinlog.simulate``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tomli_w

from converters.arrow_file import write_arrow
from converters.base import DEFAULT_BATCH_ROWS, ConversionReport
from converters.bvh import COORDINATES as WORLD_COORDINATES
from converters.schema import (
    INFERRED,
    NOT_TRACKED,
    TRACKED,
    StreamMeta,
    build_batch,
    fixed_list_array,
    kinlog_version,
    make_schema,
)
from converters.skeletons import KINECT_V2
from kinlog.session.directory import new_session_directory
from kinlog.session.manifest import Manifest, SourceSpec
from kinlog.simulate.motion import Motion
from kinlog.simulate.rig import Rig
from kinlog.simulate.sensor import _MIRROR, J, SensorModel, SensorRun, _rng, simulate_sensor

FORMAT = "kinlog_simulated"


MOCAP = "mocap"


TRUTH = "truth"


for _left, _right in KINECT_V2.left_right:
    _MIRROR[[_left, _right]] = [_right, _left]


def _meta(motion: Motion, digest: str, coordinates: str, rate_hz: float) -> StreamMeta:
    return StreamMeta(skeleton=KINECT_V2, coordinates=coordinates, source_format=FORMAT,
                      source_file=motion.name, source_sha256=digest,
                      converter="kinlog.simulate", rate_hz=rate_hz)  # fmt: skip


def _write_kinect(path: Path, run: SensorRun, meta: StreamMeta) -> ConversionReport:
    """The rows of a sensor's ``present`` slots as a kinlog Arrow file."""
    schema = make_schema(meta)
    rows = np.flatnonzero(run.present)
    report = ConversionReport(records=len(run.present), rows=len(rows))
    report.dropped.update({
        "dropped frame": int(run.dropped.sum()),
        "body lost": int((run.body_lost & ~run.dropped).sum()),
        "body out of view": int((~run.detected & ~run.body_lost & ~run.dropped).sum()),
    })  # fmt: skip

    def batches() -> Iterator[pa.RecordBatch]:
        for start in range(0, len(rows), DEFAULT_BATCH_ROWS):
            take = rows[start : start + DEFAULT_BATCH_ROWS]
            yield build_batch(schema, run.name, frame=take, device_timestamp_ns=run.device_ns[take],
                              body_id=run.body_id[take], positions=run.positions[take],
                              tracking_state=run.tracking[take])  # fmt: skip

    return write_arrow(path, schema, batches(), report)


def _write_mocap(path: Path, motion: Motion, model: SensorModel, seed: int,
                 digest: str) -> int:  # fmt: skip
    """The true joints at ``mocap_rate_hz`` with millimetre noise, world frame; rows."""
    schema = make_schema(_meta(motion, digest, WORLD_COORDINATES, model.mocap_rate_hz))
    n = int(np.floor(motion.duration_s * model.mocap_rate_hz)) + 1
    rng = _rng(seed, 0, "mocap")

    def batches() -> Iterator[pa.RecordBatch]:
        for start in range(0, n, DEFAULT_BATCH_ROWS):
            frames = np.arange(start, min(start + DEFAULT_BATCH_ROWS, n))
            t_s = frames / model.mocap_rate_hz
            shape = (len(frames), J)
            truth = motion.sample(t_s) + rng.normal(0.0, model.mocap_noise_m, (*shape, 3))
            yield build_batch(schema, MOCAP, frame=frames,
                              device_timestamp_ns=np.round(t_s * 1e9).astype(np.int64),
                              body_id=np.ones(len(frames), dtype=np.int64), positions=truth,
                              tracking_state=np.full(shape, TRACKED, np.uint8))  # fmt: skip

    write_arrow(path, schema, batches(), ConversionReport(records=n, rows=n))
    return n


def _flags_table(runs: list[SensorRun]) -> pa.Table:
    """Per sensor and capture slot: what the sensor model did (the truth behind the rows)."""
    bools = pa.list_(pa.field("joint", pa.bool_(), nullable=False), J)
    columns = {
        "sensor": pa.array(np.repeat([r.name for r in runs], [len(r.true_ns) for r in runs])),
        "frame": pa.array(np.concatenate([np.arange(len(r.true_ns)) for r in runs])),
        "true_time_ns": pa.array(np.concatenate([r.true_ns for r in runs])),
        "device_timestamp_ns": pa.array(np.concatenate([r.device_ns for r in runs])),
        "body_id": pa.array(np.concatenate([r.body_id for r in runs])),
        **{name: pa.array(np.concatenate([getattr(r, name) for r in runs])) for name in
           ("present", "dropped", "detected", "body_lost", "facing_away", "swapped")},
        **{name: fixed_list_array(np.concatenate([getattr(r, name) for r in runs]), bools)
           for name in ("in_view", "occluded")},
    }  # fmt: skip
    doc = {"joints": list(KINECT_V2.joints), "note": "in_view and occluded are per true joint, "
           "before any left/right swap; a row was written where present"}  # fmt: skip
    return pa.table(columns).replace_schema_metadata({b"kinlog": json.dumps(doc).encode()})


def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in m]


def _write_truth(folder: Path, runs: list[SensorRun], rig: Rig, document: dict[str, Any]) -> None:
    """``truth/``: extrinsics (usable as ``session create --calibration``), clock offsets,
    the simulation's parameters and the per-frame flags."""
    cameras, world = rig.to_reference()
    extrinsics = {r.name: {"matrix": _matrix(camera), "camera_to_world": _matrix(pose)}
                  for r, camera, pose in zip(runs, cameras, rig.poses(), strict=True)}  # fmt: skip
    extrinsics[MOCAP] = {"matrix": _matrix(world)}
    offsets = {r.name: {"device_minus_true_ns": r.offset_ns, "clock_offset_ns": -r.offset_ns}
               for r in runs}  # fmt: skip
    for name, doc in (("extrinsics", extrinsics), ("clock_offsets", offsets),
                      ("simulation", document)):  # fmt: skip
        (folder / f"{name}.toml").write_text(tomli_w.dumps(doc))
    pq.write_table(_flags_table(runs), folder / "flags.parquet")


def simulate_session(directory: str | Path, motion: Motion, rig: Rig | None = None,
                     model: SensorModel | None = None, seed: int = 0,
                     calibrated: bool = True) -> dict[str, Any]:  # fmt: skip
    """Simulate ``rig`` watching ``motion`` and write the session directory; all or nothing.

    Calibrated: the manifest holds the true ``to_global`` (camera -> reference camera; the
    mocap's world -> reference camera) and clock offsets (minus each device's offset), so
    sync and fusion need no estimation. Uncalibrated: identity and zero, the truth only in
    ``truth/``. Returns the summary ``kinlog simulate --json`` prints.
    """
    rig, model = rig or Rig(), model or SensorModel()
    document = {"motion": motion.name, "motion_notes": list(motion.notes), "seed": seed,
                "calibrated": calibrated, "rig": dataclasses.asdict(rig),
                "sensor_model": dataclasses.asdict(model), "joint_sources": motion.mapping,
                "kinlog_version": kinlog_version()}  # fmt: skip
    digest = hashlib.sha256(json.dumps(document, sort_keys=True).encode()).hexdigest()
    runs = [simulate_sensor(motion, pose, i, model, seed, i == rig.reference)
            for i, pose in enumerate(rig.poses())]  # fmt: skip
    cameras, world = rig.to_reference()
    target = Path(directory)
    with new_session_directory(target) as staging:
        (staging / TRUTH).mkdir()
        specs = []
        for run, camera in zip(runs, cameras, strict=True):
            _write_kinect(staging / f"{run.name}.arrow", run,
                          _meta(motion, digest, "kinect_v2_camera", model.rate_hz))  # fmt: skip
            specs.append(SourceSpec(run.name, "kinect", f"{run.name}.arrow", KINECT_V2.name,
                                    camera if calibrated else np.eye(4),
                                    -run.offset_ns if calibrated else 0))  # fmt: skip
        mocap_rows = _write_mocap(staging / f"{MOCAP}.arrow", motion, model, seed, digest)
        specs.append(SourceSpec(MOCAP, "mocap", f"{MOCAP}.arrow", KINECT_V2.name,
                                world if calibrated else np.eye(4)))  # fmt: skip
        Manifest(target.name, runs[rig.reference].name, tuple(specs)).save(staging)
        _write_truth(staging / TRUTH, runs, rig, document)
    return _summary(target, motion, runs, mocap_rows, model) | {
        "reference": runs[rig.reference].name, "calibrated": calibrated}  # fmt: skip


def _summary(target: Path, motion: Motion, runs: list[SensorRun], mocap_rows: int,
             model: SensorModel) -> dict[str, Any]:  # fmt: skip
    """Per source its frames and rows; per Kinect the shares of what went wrong."""
    sources: dict[str, Any] = {}
    for run in runs:
        rows, slots = run.present, len(run.present)
        joints = run.tracking[rows]
        sources[run.name] = {
            "frames": slots, "rows": int(rows.sum()), "body_ids": len(np.unique(run.body_id[rows])),
            "inferred_joints": round(float(np.mean(joints == INFERRED)) if rows.any() else 0, 4),
            "not_tracked_joints": round(float(np.mean(joints == NOT_TRACKED))
                                        if rows.any() else 0, 4),
            "swapped_frames": round(float(run.swapped[rows].mean()) if rows.any() else 0, 4),
            "lost_frames": round(float(np.mean(~run.detected | run.body_lost)), 4),
            "dropped_frames": round(float(run.dropped.mean()), 4),
            "clock_offset_ms": run.offset_ns / 1e6,
        }  # fmt: skip
    sources[MOCAP] = {"frames": mocap_rows, "rows": mocap_rows, "rate_hz": model.mocap_rate_hz}
    return {"session": str(target), "motion": motion.name, "duration_s": motion.duration_s,
            "sources": sources}  # fmt: skip
