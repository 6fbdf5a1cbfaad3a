"""Recording a session to Rerun (see ``kinlog.record`` for the layout)."""

from __future__ import annotations

import itertools
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.chunk as rrc
import tomli_w

from converters.arrow_file import atomic_path
from converters.schema import kinlog_version, positions_array, tracking_array
from converters.skeletons import SkeletonModel
from fusion import FusionConfig
from kinlog.errors import KinlogError
from kinlog.record import blueprint as style
from kinlog.record.blueprint import Scene, blueprint
from kinlog.record.derive import QUANTITIES, Derived, Diagnostics, compact, derive, errors
from kinlog.record.layout import (
    ChunkBatch,
    hide_labels,
    points_columns,
    scalar_columns,
    skeleton_class,
    time_indexes,
    view_coordinates,
)
from kinlog.record.live import FLUSH_TIMEOUT_S, LiveOptions, serve_until_interrupted
from kinlog.session.blocks import RowQueue, SessionBlock, finite_xyz
from kinlog.session.directory import Session
from kinlog.session.manifest import SourceSpec
from kinlog.session.placing import place
from kinlog.session.sync import SyncPlan

# Frames per send_columns chunk: ~34 s of capture, a session block (`Session.run` yields 1024
# frames, so a chunk is one block's slice, no concatenation); a chunk of one entity stays under
# a megabyte (a sensor's skeleton ~0.5 MB), its per-call cost spread over twice the frames of
# 512 (measured: 15 % less CPU time for a 10-minute recording).
CHUNK_FRAMES = 1024


MOCAP_CHUNK_ROWS = 4096


PRIMARY_FIELDS = ("noise", "swapped")
"""The primary method's result fields every recording logs: its trust (the weights that size
each sensor's points) follows from them."""

DIAGNOSTIC_FIELDS = ("vote", "fast", "d2", "theta", "fused_noise", "innovation")
"""The primary method's further result fields the diagnostics log."""


PER_SENSOR = QUANTITIES  # weight, noise, d2, vote, theta, tracking_state
"""Per-sensor quantities, one entity per quantity and sensor with a series per joint.
``likelihood`` (exp(-d2/2)) and ``likelihood_noise`` (r0 / max(likelihood, l_min)) follow
from d2 and are no longer logged (the Parquet diagnostics keep them)."""

NOISE_SD_CAP_CM = 30.0
"""Display cap of the logged noise sd, cm: ten times the base sd (r0 = (3 cm)^2), i.e. a
weight at most 1 % of a well-tracked observation's. Above it the value is logged as the cap
and flagged in ``fusion/capped/<sensor>``; the l_min sentinel (30 m) would otherwise flatten
every meaningful value to zero on the linear axis (Rerun 0.41 has no log axis)."""

DEFAULT_FOCUS_JOINT = "KneeRight"
"""The trust panel's joint unless ``--focus-joint`` says otherwise (a knee: often occluded,
so the sensors disagree and the weights move)."""

EYE_DISTANCE_M, EYE_HEIGHT_M = 2.8, 2.0
"""Where the 3D view's camera starts: this far from where the subject stood, towards the
reference camera, and this high above the floor, looking at the hips: the subject fills the
view, so the sensors' trust radii read (scroll out to see the cameras)."""

# Kinect v2 depth camera: 512 x 424 pixels, focal length ~365 px (the nominal intrinsics).
DEPTH_RESOLUTION = (512, 424)


DEPTH_FOCAL_PX = 365.0


# A truth provider: grid times (ns) -> true joint positions (n, J, 3) in the global frame,
# NaN where mocap cannot be evaluated (gaps, missing markers, outside its span).
Truth = Callable[[np.ndarray], np.ndarray]


@dataclass
class RecordOptions:
    """What ``kinlog record`` logs."""

    methods: tuple[str, ...] = ("default",)  # the first is the primary: its diagnostics
    config: FusionConfig = field(default_factory=FusionConfig)
    diagnostics: bool = True
    decimate: int = 1  # log every Nth grid frame (fusion still runs on every frame)
    body: int | None = None
    all_bodies: bool = False  # also every other fused body, under world/*/body_<id>/
    focus_joint: str = DEFAULT_FOCUS_JOINT  # the trust panel's joint


@dataclass
class RecordSummary:
    """What a recording holds, for the CLI."""

    path: Path | None
    frames: int
    logged_frames: int
    seconds: float
    bytes: int
    entities: list[str]
    sizes: dict[str, int]  # uncompressed bytes per entity family (see size_report)
    recording_id: str = ""
    recording_name: str = ""
    coverage: dict[str, object] = field(default_factory=dict)
    """The body's observed share of the take (`Session.coverage`): the mocap's span, or
    without mocap the sources'."""


class Recorder:
    """Streams one session's sources, fusion and errors into a RecordingStream."""

    def __init__(
        self,
        session: Session,
        plan: SyncPlan,
        options: RecordOptions,
        truth: Truth | None,
        rec: rr.RecordingStream,
    ) -> None:
        self.session, self.plan, self.options, self.truth, self.rec = (
            session,
            plan,
            options,
            truth,
            rec,
        )
        self.skeleton = session.skeleton
        self.sensors = [s.name for s in session.manifest.kinects]
        self.entities: set[str] = set()
        self.focus = focus_index(self.skeleton, options.focus_joint)
        self.focus_name = self.skeleton.joints[self.focus]
        self.mirror = mirror_permutation(self.skeleton)
        self.evaluation = np.asarray(self.skeleton.evaluation, dtype=np.int64)
        self.queued = ChunkBatch()
        self.mocap_rows: dict[str, int] = {}  # each mocap source's rows queued so far

    # -- static setup, logged once -------------------------------------------------------
    def log_static(self) -> None:
        """Coordinates, annotation context, sensor poses, series styles, properties."""
        reference = self.session.source(self.session.manifest.reference)[0]
        self.rec.log("world", view_coordinates(reference.coordinates), static=True)
        self.rec.log("world", rr.AnnotationContext(self._classes()), static=True)
        for s, spec in enumerate(self.session.manifest.kinects):
            self._log_camera(spec.name, spec.to_global, style.sensor_color(s))
            hide_labels(self.rec, f"world/{spec.name}/skeleton")
        hide_labels(self.rec, "world/fused/skeleton", style.FUSED_RADIUS)
        for method in self.options.methods[1:]:
            hide_labels(self.rec, f"world/methods/{method}/skeleton", style.METHOD_RADIUS)
        if self.session.manifest.mocap:
            hide_labels(self.rec, "world/mocap/skeleton", style.MOCAP_RADIUS)
        if self.truth is not None:
            hide_labels(self.rec, "world/truth/skeleton", style.TRUTH_RADIUS)
        for path, series in self._series_styles().items():
            self.rec.log(path, series, static=True)
        self._log_properties()

    def _series_styles(self) -> dict[str, rr.SeriesLines | rr.SeriesPoints]:
        """Static series names and colours: each named by whose value it is (sensor, joint,
        method), per-sensor series in the sensor's 3D colour; discrete quantities as points."""
        joints = list(self.skeleton.joints)
        styles: dict[str, rr.SeriesLines | rr.SeriesPoints] = {}
        if self.options.diagnostics:
            points = {"vote", "tracking_state"}
            units = {"weight": "", "noise": " (cm)", "theta": " (cm)", "d2": ""}
            for s, sensor in enumerate(self.sensors):
                color = style.sensor_color(s)
                for q in PER_SENSOR:
                    names = [f"{sensor} {j} {q}{units.get(q, '')}" for j in joints]
                    styles[f"fusion/{q}/{sensor}"] = (
                        _points(names, [color] * len(joints))
                        if q in points
                        else rr.SeriesLines(names=names, colors=[color] * len(joints))
                    )
                styles[f"fusion/capped/{sensor}"] = _points(
                    [f"{sensor} {j} capped" for j in joints], [color] * len(joints)
                )
                styles[f"fusion/swapped/{sensor}"] = _points([f"{sensor} swapped"], [color])
            colors = [style.sensor_color(s) for s in range(len(self.sensors))]
            for flag in ("capped", "discontinuous"):
                styles[f"fusion/{flag}_share"] = rr.SeriesLines(
                    names=[f"{sensor}: share of joints {flag}" for sensor in self.sensors],
                    colors=colors,
                )
            styles["fusion/fast"] = _points([f"{j} fast" for j in joints], None)
            styles["fusion/fused_noise"] = rr.SeriesLines(
                names=[f"fused {j} noise sd (cm)" for j in joints]
            )
            styles["fusion/innovation"] = rr.SeriesLines(
                names=[f"fused {j} innovation (cm)" for j in joints]
            )
            focus = f"focus/{self.focus_name}"
            what = {"weight": "weight", "noise": "noise sd (cm)", "d2": "d2", "vote": "vote"}
            for q, label in what.items():
                names = [f"{sensor} {self.focus_name} {label}" for sensor in self.sensors]
                styles[f"{focus}/{q}"] = (
                    _points(names, colors, size=3.0)
                    if q == "vote"
                    else rr.SeriesLines(names=names, colors=colors, widths=[2.0] * len(colors))
                )
        if self.truth is not None:
            for m, method in enumerate(self.options.methods):
                styles[f"error/{method}/mean"] = rr.SeriesLines(
                    names=[f"{method}: mean error, {len(self.skeleton.evaluation)} joints (cm)"],
                    colors=[style.method_color(m)],
                    widths=[2.0],
                )
                styles[f"error/{method}/joints"] = rr.SeriesLines(
                    names=[f"{method} {j} error (cm)" for j in joints],
                    colors=[style.method_color(m)] * len(joints),
                    visible_series=[j == self.focus for j in range(len(joints))],
                )
        return styles

    def _classes(self) -> list[rr.ClassDescription]:
        classes = [
            skeleton_class(s + 1, name, style.sensor_color(s), self.skeleton)
            for s, name in enumerate(self.sensors)
        ]
        classes.append(skeleton_class(100, "fused", style.FUSED_COLOR, self.skeleton))
        classes.append(
            skeleton_class(101, "other methods", style.OTHER_METHOD_COLOR, self.skeleton)
        )
        classes.append(
            skeleton_class(199, "truth (mocap on the grid)", style.TRUTH_COLOR, self.skeleton)
        )
        for m, spec in enumerate(self.session.manifest.mocap):
            classes.append(
                skeleton_class(200 + m, spec.name, style.MOCAP_COLOR, self._mocap_model(spec))
            )
        return classes

    def _mocap_model(self, spec: SourceSpec) -> SkeletonModel:
        return self.session.source(spec.name)[0].skeleton

    def _log_camera(self, name: str, to_global: np.ndarray, color: tuple[int, int, int]) -> None:
        """Where the sensor stood: its pose in the global frame and a depth-camera frustum."""
        path = f"world/{name}/camera"
        self.rec.log(
            path,
            rr.Transform3D(translation=to_global[:3, 3], mat3x3=to_global[:3, :3]),
            static=True,
        )
        width, height = DEPTH_RESOLUTION
        self.rec.log(
            path,
            rr.Pinhole(
                focal_length=DEPTH_FOCAL_PX,
                width=width,
                height=height,
                camera_xyz=view_coordinates(self.session.source(name)[0].coordinates),
                image_plane_distance=0.2,
                color=color,
            ),
            static=True,
        )

    def _log_properties(self) -> None:
        """Session, sources, calibration, fusion config and kinlog version, in the file."""
        manifest = self.session.manifest
        self.rec.send_property(
            "session",
            rr.AnyValues(
                name=manifest.name,
                reference=manifest.reference,
                kinlog_version=kinlog_version(),
                sources=[s.name for s in manifest.sources],
                skeleton=self.skeleton.name,
                methods=list(self.options.methods),
                focus_joint=self.focus_name,
                noise_sd_cap_cm=NOISE_SD_CAP_CM,
            ),
        )
        transforms: dict[str, Any] = {
            s.name: s.to_global.reshape(-1).tolist() for s in manifest.sources
        }
        self.rec.send_property(
            "calibration",
            rr.AnyValues(**transforms),
        )
        self.rec.send_property(
            "fusion_config",
            rr.AnyValues(toml=tomli_w.dumps({"fusion": self.options.config.to_dict()})),
        )

    # -- streaming ----------------------------------------------------------------------
    def run(self, blocks: Iterable[SessionBlock] | None = None) -> int:
        """Fuse with every method, logging a chunk at a time; returns frames logged (the next
        block is fused in the background while this one is logged: `Session.run`).
        ``blocks``: that pipeline when the caller started it already (`record_session`
        does, so that the next block is fused during the set-up)."""
        if blocks is None:
            blocks = self.session.run(self.options.methods, self.options.config, self.plan)
        logged = self._stream(blocks, self._logged, self._flush)
        self._queue_mocap(1.0)  # what the chunks of frames left of the mocap
        self._send_queued()
        return logged

    def _stream(
        self,
        blocks: Iterable[SessionBlock],
        select: Callable[[SessionBlock], dict[str, np.ndarray]],
        flush: Callable[[dict[str, np.ndarray]], int],
    ) -> int:
        """Each block's ``select``ed arrays (its logged rows only) regrouped into chunks of
        ``CHUNK_FRAMES`` rows, each handed to ``flush``; returns the rows flushed."""
        queue, logged = RowQueue(), 0
        for block in blocks:
            rows = self._kept_rows(block)
            queue.put({name: values[rows] for name, values in select(block).items()})
            del block  # the fields not logged go now, not when the next block is fused
            while len(queue) >= CHUNK_FRAMES:
                logged += flush(queue.take(CHUNK_FRAMES))
        return logged + flush(queue.take())

    def _kept_rows(self, block: SessionBlock) -> slice | np.ndarray:
        """The rows of ``block`` that are logged: every ``decimate``-th grid frame."""
        if self.options.decimate == 1:
            return slice(None)
        return np.flatnonzero(np.asarray(block.frames) % self.options.decimate == 0)

    @staticmethod
    def _observed(block: SessionBlock) -> dict[str, np.ndarray]:
        """The block's grid index, time and every sensor's observations, by name."""
        obs = block.observations
        return {"frame": np.arange(block.start, block.start + len(block)), "t_ns": obs.t_ns,
                "positions": obs.positions, "valid": obs.valid}  # fmt: skip

    def _logged(self, block: SessionBlock) -> dict[str, np.ndarray]:
        """What `_flush` logs of ``block``, by name: grid index, time, every sensor's
        observations, each method's estimate and the primary method's trust and (with
        diagnostics) every logged intermediate."""
        arrays = self._observed(block)
        primary = block.arrays[self.options.methods[0]]
        names = PRIMARY_FIELDS + (DIAGNOSTIC_FIELDS if self.options.diagnostics else ())
        arrays |= {f"primary.{name}": getattr(primary, name) for name in names}
        if self.options.diagnostics:
            arrays["tracking_state"] = block.observations.tracking_state
        arrays |= {f"{m}.position": block.arrays[m].position for m in self.options.methods}
        return arrays

    def run_other_body(self, body: int) -> None:
        """Another person in the scene: the primary method's fused skeleton at
        ``world/fused/body_<id>/skeleton`` and each sensor's view of that person at
        ``world/<sensor>/body_<id>/skeleton`` (diagnostics and errors stay the subject's)."""
        method = self.options.methods[0]

        def select(block: SessionBlock) -> dict[str, np.ndarray]:
            return self._observed(block) | {"estimate": block.arrays[method].position}

        blocks = self.session.run(method, self.options.config, self.session.plan(body))
        self._stream(blocks, select, lambda chunk: self._flush_body(body, chunk))

    def _flush_body(self, body: int, chunk: dict[str, np.ndarray]) -> int:
        """Log one chunk of another body's frames (`run_other_body`); returns its rows."""
        if not chunk:
            return 0
        index = self._indexes(chunk["frame"], chunk["t_ns"])
        positions = chunk["positions"]
        observed = chunk["valid"] & finite_xyz(positions)
        for s, sensor in enumerate(self.sensors):
            path = f"world/{sensor}/body_{body}/skeleton"
            hide_labels(self.rec, path)
            self._send_skeleton(path, index, positions[:, s], observed[:, s], s + 1)
        path = f"world/fused/body_{body}/skeleton"
        hide_labels(self.rec, path, style.FUSED_RADIUS)
        self._send_skeleton(path, index, chunk["estimate"], None, 100)
        self._send_queued()
        return len(chunk["estimate"])

    def _indexes(self, frames: np.ndarray | None, t_ns: np.ndarray) -> list[rr.TimeColumn]:
        return time_indexes(frames, t_ns, self.plan.grid.anchor_ns)

    def _send(
        self, path: str, indexes: list[rr.TimeColumn], columns: list[rr.ComponentColumn]
    ) -> None:
        """Queue a column set for `_send_queued` (a chunk of frames goes out in one call)."""
        self.queued.add(path, indexes, columns)
        self.entities.add(path)

    def _send_queued(self) -> None:
        """Send the queued chunks once the sinks have taken everything sent before them
        (`delivered`): at most one chunk of frames is waiting to be written while the next is
        built. Without the wait the sinks' queue is unbounded: when the file writer falls
        behind (two busy cores, or the kernel throttling a long file's writeback) a 60-minute
        recording piled up 100-300 MB in it, on some runs and not others; with it the peak
        stays that of the first minutes, and the record is no slower (the writer catches up
        while the next chunk is built)."""
        if self.queued:
            delivered(self.rec)
            self.queued.send(self.rec)

    def _scalars(self, path: str, index: list[rr.TimeColumn], values: np.ndarray) -> None:
        self._send(path, index, scalar_columns(values))

    def _flush(self, chunk: dict[str, np.ndarray]) -> int:
        """Log one chunk of frames (`_logged`'s arrays, ``CHUNK_FRAMES`` rows at most)."""
        if not chunk:
            return 0
        frames, t_ns = chunk["frame"], chunk["t_ns"]
        index = self._indexes(frames, t_ns)
        primary = self.options.methods[0]
        diagnostics = (
            Diagnostics(chunk["tracking_state"], chunk["primary.vote"], chunk["primary.fast"],
                        chunk["primary.d2"], chunk["primary.theta"])
            if self.options.diagnostics else None
        )  # fmt: skip
        # every sensor's trust and diagnostics sensor-major (a sensor's (n, J) slice of an
        # (n, S, J) array is strided, and each send would copy it again), one pass
        positions = chunk["positions"]
        derived = derive(positions, chunk["valid"], chunk["primary.noise"],
                         chunk["primary.swapped"], self.mirror, NOISE_SD_CAP_CM,
                         diagnostics)  # fmt: skip
        for s, sensor in enumerate(self.sensors):
            self._send_skeleton(
                f"world/{sensor}/skeleton",
                index,
                positions[:, s],  # compact reads the strided slice in place
                derived.observed[s],
                s + 1,
                derived.radii[s],
            )
        for method in self.options.methods:
            estimate = chunk[f"{method}.position"]
            path = (
                "world/fused/skeleton" if method == primary else f"world/methods/{method}/skeleton"
            )
            self._send_skeleton(path, index, estimate, None, 100 if method == primary else 101)
        if self.options.diagnostics:
            self._send_diagnostics(frames, t_ns, index, chunk, derived)
        if self.truth is not None:
            self._send_errors(index, t_ns, chunk)
        self._queue_mocap((int(frames[-1]) + 1) / self.plan.grid.frames)
        self._send_queued()
        return len(frames)

    def _send_skeleton(
        self,
        path: str,
        index: list[rr.TimeColumn],
        points: np.ndarray,
        present: np.ndarray | None,
        class_id: int,
        radii: np.ndarray | None = None,
    ) -> None:
        """Queue the Points3D column set of ``points`` (n, J, 3) where ``present`` (n, J), or
        without it where finite (`compact`)."""
        self._send(path, index, points_columns(compact(points, present, radii), class_id))

    def _send_diagnostics(
        self,
        frames: np.ndarray,
        t_ns: np.ndarray,
        index: list[rr.TimeColumn],
        chunk: dict[str, np.ndarray],
        derived: Derived,
    ) -> None:
        by_sensor = dict(zip(PER_SENSOR, derived.quantities, strict=True))  # each (S, n, J)
        for s, sensor in enumerate(self.sensors):
            for quantity in PER_SENSOR:
                self._scalars(f"fusion/{quantity}/{sensor}", index, by_sensor[quantity][s])
            self._scalars(f"fusion/swapped/{sensor}", index, derived.swapped[s][:, None])
            # only frames with a flag: a capped share above 0 (infinite: capped, none seen)
            rows = np.flatnonzero(derived.shares[0, :, s] > 0)
            if len(rows):
                values = np.where(derived.capped[s][rows], 1.0, np.nan)
                self._scalars(
                    f"fusion/capped/{sensor}", self._indexes(frames[rows], t_ns[rows]), values
                )
        for flag, share in zip(("capped", "discontinuous"), derived.shares, strict=True):
            self._scalars(f"fusion/{flag}_share", index, share)  # NaN: the sensor saw nothing
        fused_noise = chunk["primary.fused_noise"].astype(np.float64)
        per_joint = {
            "fast": chunk["primary.fast"].astype(bool),
            "fused_noise": 100 * np.sqrt(fused_noise),
            "innovation": 100 * vector_norm(chunk["primary.innovation"]),
        }
        for quantity, values in per_joint.items():
            self._scalars(f"fusion/{quantity}", index, values)
        focus = f"focus/{self.focus_name}"
        for quantity in ("weight", "noise", "d2", "vote"):  # (n, S) each
            self._scalars(f"{focus}/{quantity}", index, by_sensor[quantity][:, :, self.focus].T)

    def _send_errors(
        self, index: list[rr.TimeColumn], t_ns: np.ndarray, chunk: dict[str, np.ndarray]
    ) -> None:
        assert self.truth is not None
        truth = self.truth(t_ns)
        self._send_skeleton("world/truth/skeleton", index, truth, None, 199)
        for method in self.options.methods:
            error_cm, mean = errors(chunk[f"{method}.position"], truth, self.evaluation)
            self._scalars(f"error/{method}/joints", index, error_cm)
            self._scalars(f"error/{method}/mean", index, mean)  # NaN: no evaluable joint

    def _queue_mocap(self, done: float) -> None:
        """Each mocap source at its own rate, on ``time`` only, in the global frame (the
        truth on the grid, on both timelines, is ``world/truth/skeleton``): queued up to the
        share ``done`` of its rows in whole pieces of ``MOCAP_CHUNK_ROWS`` (1: every row
        left). Each chunk of frames queues its share, so a live viewer sees the mocap as the
        frames arrive, and the mocap is read and sent while the next block is fused instead
        of after the stream."""
        for m, spec in enumerate(self.session.manifest.mocap):
            stop = self.session.source(spec.name)[1].num_rows
            if done < 1:
                stop = int(stop * done) // MOCAP_CHUNK_ROWS * MOCAP_CHUNK_ROWS
            for start in range(self.mocap_rows.get(spec.name, 0), stop, MOCAP_CHUNK_ROWS):
                end = min(start + MOCAP_CHUNK_ROWS, stop)
                t_ns, points, present = mocap_rows(self.session, spec, start, end)
                self._send_skeleton(
                    "world/mocap/skeleton", self._indexes(None, t_ns), points, present, 200 + m
                )
                self.mocap_rows[spec.name] = end


def mocap_rows(
    session: Session, spec: SourceSpec, start: int, stop: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``start:stop`` of the mocap source ``spec`` as the recording shows them: times
    on the session clock (ns), every point in the global frame (n, J, 3) and which are
    present (tracked and finite), the pages read handed back after."""
    meta, table = session.source(spec.name)
    rows = table.slice(start, stop - start)
    t_ns = rows.column("timestamp_ns").to_numpy() + spec.clock_offset_ns
    points = np.empty((rows.num_rows, meta.skeleton.n_joints, 3))
    tracking = np.empty(points.shape[:2], dtype=np.uint8)
    place(positions_array(rows), tracking_array(rows), np.arange(meta.skeleton.n_joints),
          np.arange(rows.num_rows), spec.to_global, points, tracking)  # fmt: skip
    session.release_pages()
    return t_ns, points, (tracking > 0) & finite_xyz(points)


def _points(
    names: list[str], colors: list[tuple[int, int, int]] | None, size: float = 2.0
) -> rr.SeriesPoints:
    """A discrete quantity's series style: points (lines between 0 and 1 are barcodes)."""
    return rr.SeriesPoints(
        names=names,
        colors=colors,
        markers=["circle"] * len(names),
        marker_sizes=[size] * len(names),
    )


def focus_index(skeleton: SkeletonModel, name: str) -> int:
    """The focus joint's index (the model's aliases accepted), or a one-line error."""
    try:
        return skeleton.index(name)
    except KeyError:
        if name == DEFAULT_FOCUS_JOINT:  # another skeleton: its right knee by any spelling
            for j, joint in enumerate(skeleton.joints):
                if joint.replace("_", "").lower() == "kneeright":
                    return j
            return 0
        raise KinlogError(
            f"no joint {name!r} in skeleton {skeleton.name!r}; known: {', '.join(skeleton.joints)}"
        ) from None


def mirror_permutation(skeleton: SkeletonModel) -> np.ndarray:
    """(J,) the joint each joint becomes under swap correction (left <-> right)."""
    perm = np.arange(skeleton.n_joints)
    for left, right in skeleton.left_right:
        perm[left], perm[right] = right, left
    return perm


def vector_norm(vectors: np.ndarray) -> np.ndarray:
    """(...) the Euclidean length of each (..., 3) vector: what ``np.linalg.norm(v, axis=-1)``
    gives (the same sum of the squares in the same order, bit for bit), without numpy's slow
    reduction over a trailing axis of three."""
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return np.sqrt(x * x + y * y + z * z)


def size_report(path: Path) -> dict[str, int]:
    """Bytes per entity family (``world/<source>``, ``fusion/<quantity>``, ``error/<method>``;
    the first two path components) in a recording: the uncompressed size of its chunks
    (about what the viewer holds in memory; the file itself is compressed).

    Read from the file's footer, its chunk manifest, which lists every chunk's entity and
    uncompressed Arrow IPC size: no chunk is decoded (decoding them all took longer than a
    tenth of the whole recording). A file without a footer (a stream saved by a viewer) is
    decoded chunk by chunk instead, each chunk counted by its Arrow size in memory."""
    sizes: dict[str, int] = {}
    reader = rrc.RrdReader(path)
    pairs: Iterable[tuple[str, int]]
    try:  # the footer's manifest (rerun 0.41's LazyStore._chunk_index: one row per chunk)
        _, index = reader.store()._internal._chunk_index()
        entities = index.column("chunk_entity_path").to_pylist()
        nbytes = index.column("chunk_byte_size_uncompressed").to_pylist()
        pairs = zip(entities, nbytes, strict=True)
    except (AttributeError, KeyError, ValueError, NotImplementedError):
        pairs = ((c.entity_path, c.to_record_batch().nbytes) for c in reader.stream())
    for entity, size in pairs:
        family = "/".join(entity.strip("/").split("/")[:2]) or "/"
        sizes[family] = sizes.get(family, 0) + int(size)
    return dict(sorted(sizes.items(), key=lambda kv: -kv[1]))


def primed(blocks: Iterator[SessionBlock]) -> Iterator[SessionBlock]:
    """``blocks`` with the first one made now (and with it the next one started in
    `Session.run`'s background thread), not at the first ``next``."""
    first = next(blocks, None)
    return blocks if first is None else itertools.chain([first], blocks)


def delivered(rec: rr.RecordingStream) -> None:
    """Wait until the sinks of ``rec`` have taken everything sent (the file written, a viewer
    sent to); a `KinlogError` after `FLUSH_TIMEOUT_S` (a viewer that stopped reading)."""
    try:
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except Exception as err:
        raise KinlogError(
            f"the recording was not delivered within {FLUSH_TIMEOUT_S:g} s: {err}"
        ) from None


def recording_name(session: str, method: str, when: datetime | None = None) -> str:
    """The name the viewer lists a recording under: session, primary method, UTC time."""
    when = when or datetime.now(UTC)
    return f"{session} · {method} · {when:%Y-%m-%d %H:%M:%S} UTC"


def scene_of(
    session: Session, options: RecordOptions, has_truth: bool, plan: SyncPlan | None = None
) -> Scene:
    """What the blueprint needs: sensors, methods, focus joint and the floor (the estimate
    of `Session.floor`, or without one a plane 1 m below the reference camera, normal to its
    own up axis), with a camera that looks at the subject from behind the reference. ``plan``:
    the main subject's plan when the caller has it (the floor estimate samples it)."""
    skeleton = session.skeleton
    focus = skeleton.joints[focus_index(skeleton, options.focus_joint)]
    floor = session.floor(plan)
    if floor is not None:
        up, origin = np.asarray(floor.up, float), np.asarray(floor.origin, float)
    else:
        reference = session.source(session.manifest.reference)[0]
        up = style.camera_up(reference.coordinates)
        origin = -1.0 * up
    up = up / np.linalg.norm(up)
    # the reference camera sits at the global origin; look from behind and above it
    forward = origin - (origin @ up) * up
    if np.linalg.norm(forward) < 1e-6:
        forward = np.array([0.0, 0.0, 1.0]) - up[2] * up
    forward = forward / np.linalg.norm(forward)
    # on the reference camera's side of the subject (it sits at the global origin), above
    eye = origin - EYE_DISTANCE_M * forward + EYE_HEIGHT_M * up
    target = origin + 0.8 * up
    return Scene(
        sensors=[s.name for s in session.manifest.kinects],
        methods=list(options.methods),
        focus=focus,
        has_truth=has_truth,
        diagnostics=options.diagnostics,
        floor_up=up,
        floor_origin=origin,
        eye=(eye, target),
    )


def record_session(
    session: Session,
    output: Path | None,
    options: RecordOptions,
    truth: Truth | None = None,
    live: LiveOptions | None = None,
) -> RecordSummary:
    """Record ``session`` into ``output`` (.rrd, written to a temporary file then renamed)
    and/or the live sinks of ``live``; with ``live.serve`` it returns after Ctrl-C.

    Every call is its own recording (a fresh UUID as recording id), so two recordings of one
    session open side by side instead of merging."""
    if options.decimate < 1:
        raise KinlogError(f"--decimate must be at least 1, got {options.decimate}")
    live = live or LiveOptions()
    output = None if output is None else Path(output)
    if output is None and not live.any:
        raise KinlogError("nowhere to record to: give -o FILE.rrd, --spawn, --connect or --serve")
    live.check()
    start = time.perf_counter()
    plan = session.plan(options.body)
    with ExitStack() as stack:
        # the pipeline first: its start-up checks and warnings come before any set-up, and
        # the next block is fused in the background while the floor, the sinks, the
        # blueprint and the static entities are set up on this thread; a set-up that fails
        # stops that thread on the way out
        pipeline = session.run(options.methods, options.config, plan)
        stack.callback(getattr(pipeline, "close", lambda: None))
        blocks = primed(pipeline)
        # the floor estimate samples the main subject's plan: this one, unless --body chose
        # another
        scene = scene_of(
            session, options, truth is not None, plan if options.body is None else None
        )
        recording_id = str(uuid.uuid4())
        name = recording_name(session.manifest.name, options.methods[0])
        rec = rr.RecordingStream("kinlog", recording_id=recording_id, send_properties=True)
        tmp = None if output is None else stack.enter_context(atomic_path(output))
        try:
            live.start(rec)
            sinks: list[rr.GrpcSink | rr.GrpcServerSink | rr.FileSink] = (
                [rr.FileSink(tmp)] if tmp is not None else []
            ) + live.sinks()
            rec.set_sinks(*sinks, default_blueprint=blueprint(scene, NOISE_SD_CAP_CM))
            rec.send_recording_name(name)
            recorder = Recorder(session, plan, options, truth, rec)
            recorder.log_static()
            logged = recorder.run(blocks)
            if options.all_bodies:
                others: dict[str, object] = plan.bodies.get("bodies", {})  # type: ignore[assignment]
                for body in others:
                    if body != plan.bodies.get("main"):
                        recorder.run_other_body(int(body))
            delivered(rec)
            seconds = time.perf_counter() - start
            if live.serve:
                serve_until_interrupted(live.serve_port)
        finally:
            rec.disconnect()  # closes the file (and writes its footer) before the rename
    return RecordSummary(
        output,
        plan.grid.frames,
        logged,
        seconds,
        0 if output is None else output.stat().st_size,
        sorted(recorder.entities),
        {} if output is None else size_report(output),
        recording_id,
        name,
        session.coverage(plan),
    )
