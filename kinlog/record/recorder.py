"""Recording a session to Rerun (see ``kinlog.record`` for the layout)."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.chunk as rrc
import tomli_w

from converters.arrow_file import atomic_path
from converters.schema import kinlog_version, positions_array, tracking_array
from converters.skeletons import SkeletonModel
from fusion import FrameGroup, FusionConfig, StepResult
from kinlog.errors import KinlogError
from kinlog.record.layout import send_skeleton, skeleton_class, time_indexes, view_coordinates
from kinlog.record.live import LiveOptions, serve_until_interrupted
from kinlog.session.directory import Session
from kinlog.session.manifest import SourceSpec
from kinlog.session.sync import SyncPlan

# Frames per send_columns chunk: ~17 s of capture; a chunk of 5 sensors' diagnostics is a few MB.
CHUNK_FRAMES = 512


MOCAP_CHUNK_ROWS = 4096


PER_SENSOR = ("d2", "likelihood", "vote", "likelihood_noise", "noise", "theta")


# Kinect v2 depth camera: 512 x 424 pixels, focal length ~365 px (the nominal intrinsics).
DEPTH_RESOLUTION = (512, 424)


DEPTH_FOCAL_PX = 365.0


PALETTE = [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (250, 190, 212),
]


FUSED_COLOR, MOCAP_COLOR, METHOD_COLOR = (255, 255, 255), (128, 128, 128), (100, 100, 160)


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


@dataclass
class _Chunk:
    """Logged frames of one chunk: indices, times, groups and each method's results."""

    frames: list[int] = field(default_factory=list)
    times: list[int] = field(default_factory=list)
    groups: list[FrameGroup] = field(default_factory=list)
    results: dict[str, list[StepResult]] = field(default_factory=dict)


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

    # -- static setup, logged once -------------------------------------------------------
    def log_static(self) -> None:
        """Coordinates, annotation context, sensor poses, series names, properties."""
        reference = self.session.source(self.session.manifest.reference)[0]
        self.rec.log("world", view_coordinates(reference.coordinates), static=True)
        self.rec.log("world", rr.AnnotationContext(self._classes()), static=True)
        for s, spec in enumerate(self.session.manifest.kinects):
            self._log_camera(spec.name, spec.to_global, PALETTE[s % len(PALETTE)])
        joints = list(self.skeleton.joints)
        names = (
            {
                f"fusion/{q}/{sensor}": joints
                for q in (*PER_SENSOR, "tracking_state")
                for sensor in self.sensors
            }
            if self.options.diagnostics
            else {}
        )
        if self.options.diagnostics:
            names |= {f"fusion/{q}": joints for q in ("fast", "fused_noise", "innovation")}
            names |= {f"fusion/swapped/{sensor}": ["swapped"] for sensor in self.sensors}
        if self.truth is not None:
            names |= {f"error/{m}": [*joints, "mean"] for m in self.options.methods}
        for path, series in names.items():
            self.rec.log(path, rr.SeriesLines(names=series), static=True)
        self._log_properties()

    def _classes(self) -> list[rr.ClassDescription]:
        classes = [
            skeleton_class(s + 1, name, PALETTE[s % len(PALETTE)], self.skeleton)
            for s, name in enumerate(self.sensors)
        ]
        classes.append(skeleton_class(100, "fused", FUSED_COLOR, self.skeleton))
        classes.append(skeleton_class(101, "other methods", METHOD_COLOR, self.skeleton))
        for m, spec in enumerate(self.session.manifest.mocap):
            classes.append(skeleton_class(200 + m, spec.name, MOCAP_COLOR, self._mocap_model(spec)))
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
                image_plane_distance=0.3,
                color=color,
            ),
            static=True,
        )

    def _log_properties(self) -> None:
        """Session, sources, calibration, fusion config and kinlog version, in the file."""
        manifest = self.session.manifest
        self.rec.send_recording_name(f"kinlog: {manifest.name}")
        self.rec.send_property(
            "session",
            rr.AnyValues(
                name=manifest.name,
                reference=manifest.reference,
                kinlog_version=kinlog_version(),
                sources=[s.name for s in manifest.sources],
                skeleton=self.skeleton.name,
                methods=list(self.options.methods),
            ),
        )
        self.rec.send_property(
            "calibration",
            rr.AnyValues(**{s.name: s.to_global.reshape(-1).tolist() for s in manifest.sources}),
        )
        self.rec.send_property(
            "fusion_config",
            rr.AnyValues(toml=tomli_w.dumps({"fusion": self.options.config.to_dict()})),
        )

    # -- streaming ----------------------------------------------------------------------
    def run(self) -> int:
        """Fuse with every method, logging a chunk at a time; returns frames logged."""
        methods = self.options.methods
        chunk, logged = _Chunk(results={m: [] for m in methods}), 0
        for block in self.session.run(methods, self.options.config, self.plan):
            for k, frame in enumerate(block.frames):
                if frame % self.options.decimate:
                    continue
                chunk.frames.append(frame)
                chunk.times.append(block.groups[k].t_ns)
                chunk.groups.append(block.groups[k])
                for m, results in block.results.items():
                    chunk.results[m].append(results[k])
                if len(chunk.frames) >= CHUNK_FRAMES:
                    logged += self._flush(chunk)
                    chunk = _Chunk(results={m: [] for m in methods})
        logged += self._flush(chunk)
        self._log_mocap()
        return logged

    def run_other_body(self, body: int) -> None:
        """Another person in the scene: the primary method's fused skeleton at
        ``world/fused/body_<id>/skeleton`` and each sensor's view of that person at
        ``world/<sensor>/body_<id>/skeleton`` (diagnostics and errors stay the subject's)."""
        plan = self.session.plan(body)
        method = self.options.methods[0]
        buffer: list[tuple[int, FrameGroup, StepResult]] = []
        for frame, (group, result) in enumerate(
            self.session.fuse(method, self.options.config, plan)
        ):
            if frame % self.options.decimate == 0:
                buffer.append((frame, group, result))
            if len(buffer) >= CHUNK_FRAMES:
                self._flush_body(body, buffer)
                buffer = []
        self._flush_body(body, buffer)

    def _flush_body(self, body: int, buffer: list[tuple[int, FrameGroup, StepResult]]) -> None:
        if not buffer:
            return
        frames = np.array([f for f, _, _ in buffer])
        index = self._indexes(frames, np.array([g.t_ns for _, g, _ in buffer], dtype=np.int64))
        positions = np.stack([g.positions for _, g, _ in buffer])
        observed = np.stack([g.valid for _, g, _ in buffer]) & np.isfinite(positions).all(-1)
        for s, sensor in enumerate(self.sensors):
            self._send_skeleton(
                f"world/{sensor}/body_{body}/skeleton",
                index,
                positions[:, s],
                observed[:, s],
                s + 1,
            )
        estimate = np.stack([r.position for _, _, r in buffer])
        self._send_skeleton(
            f"world/fused/body_{body}/skeleton", index, estimate, np.isfinite(estimate).all(-1), 100
        )

    def _indexes(self, frames: np.ndarray | None, t_ns: np.ndarray) -> list[rr.TimeColumn]:
        return time_indexes(frames, t_ns, self.plan.grid.anchor_ns)

    def _send(self, path: str, indexes: list[rr.TimeColumn], columns: object) -> None:
        self.rec.send_columns(path, indexes=indexes, columns=columns)  # type: ignore[arg-type]
        self.entities.add(path)

    def _flush(self, chunk: _Chunk) -> int:
        if not chunk.frames:
            return 0
        frames = np.array(chunk.frames)
        t_ns = np.array(chunk.times, dtype=np.int64)
        index = self._indexes(frames, t_ns)
        positions = np.stack([g.positions for g in chunk.groups])  # (n, S, J, 3)
        observed = np.stack([g.valid for g in chunk.groups]) & np.isfinite(positions).all(-1)
        for s, sensor in enumerate(self.sensors):
            self._send_skeleton(
                f"world/{sensor}/skeleton", index, positions[:, s], observed[:, s], s + 1
            )
        primary = self.options.methods[0]
        for method in self.options.methods:
            estimate = np.stack([r.position for r in chunk.results[method]])
            path = (
                "world/fused/skeleton" if method == primary else f"world/methods/{method}/skeleton"
            )
            self._send_skeleton(
                path,
                index,
                estimate,
                np.isfinite(estimate).all(-1),
                100 if method == primary else 101,
            )
        if self.options.diagnostics:
            self._send_diagnostics(index, chunk.results[primary], chunk.groups)
        if self.truth is not None:
            self._send_errors(index, t_ns, chunk.results)
        return len(frames)

    def _send_skeleton(
        self,
        path: str,
        index: list[rr.TimeColumn],
        points: np.ndarray,
        present: np.ndarray,
        class_id: int,
    ) -> None:
        send_skeleton(self.rec, path, index, points, present, class_id)
        self.entities.add(path)

    def _send_diagnostics(
        self, index: list[rr.TimeColumn], results: list[StepResult], groups: list[FrameGroup]
    ) -> None:
        for quantity in PER_SENSOR:
            values = np.stack([getattr(r, quantity) for r in results]).astype(np.float64)
            for s, sensor in enumerate(self.sensors):
                self._send(
                    f"fusion/{quantity}/{sensor}", index, rr.Scalars.columns(scalars=values[:, s])
                )
        tracking = np.stack([g.tracking_state for g in groups]).astype(np.float64)
        swapped = np.stack([r.swapped for r in results]).astype(np.float64)  # (n, S)
        for s, sensor in enumerate(self.sensors):
            self._send(
                f"fusion/tracking_state/{sensor}", index, rr.Scalars.columns(scalars=tracking[:, s])
            )
            self._send(
                f"fusion/swapped/{sensor}", index, rr.Scalars.columns(scalars=swapped[:, s : s + 1])
            )
        per_joint = {
            "fast": np.stack([r.fast for r in results]).astype(np.float64),
            "fused_noise": np.stack([r.fused_noise for r in results]),
            "innovation": np.linalg.norm(np.stack([r.innovation for r in results]), axis=-1),
        }
        for quantity, values in per_joint.items():
            self._send(f"fusion/{quantity}", index, rr.Scalars.columns(scalars=values))

    def _send_errors(
        self, index: list[rr.TimeColumn], t_ns: np.ndarray, results: dict[str, list[StepResult]]
    ) -> None:
        assert self.truth is not None
        truth = self.truth(t_ns)
        evaluation = list(self.skeleton.evaluation)
        for method, res in results.items():
            estimate = np.stack([r.position for r in res])
            error_cm = 100 * np.linalg.norm(estimate - truth, axis=-1)
            with warnings.catch_warnings():  # frames with no evaluable joint: NaN, quietly
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(error_cm[:, evaluation], axis=1)
            self._send(
                f"error/{method}",
                index,
                rr.Scalars.columns(scalars=np.column_stack([error_cm, mean])),
            )

    def _log_mocap(self) -> None:
        """Each mocap source at its own rate, on ``time`` only, in the global frame."""
        for m, spec in enumerate(self.session.manifest.mocap):
            _, table = self.session.source(spec.name)
            rot, shift = spec.to_global[:3, :3], spec.to_global[:3, 3]
            for start in range(0, table.num_rows, MOCAP_CHUNK_ROWS):
                rows = table.slice(start, MOCAP_CHUNK_ROWS)
                t_ns = rows.column("timestamp_ns").to_numpy() + spec.clock_offset_ns
                points = positions_array(rows).astype(np.float64) @ rot.T + shift
                present = (tracking_array(rows) > 0) & np.isfinite(points).all(-1)
                self._send_skeleton(
                    "world/mocap/skeleton", self._indexes(None, t_ns), points, present, 200 + m
                )
                self.session.release_pages()


def blueprint(sensors: list[str], has_errors: bool, diagnostics: bool) -> rrb.Blueprint:
    """The default layout: 3D world; a tab per diagnostic quantity; a tab per sensor."""
    tabs: list[rrb.View | rrb.Container] = [rrb.Spatial3DView(origin="world", name="3D")]
    if has_errors:
        tabs.append(rrb.TimeSeriesView(origin="error", name="error vs mocap (cm)"))
    if diagnostics:
        quantities = (*PER_SENSOR, "tracking_state", "swapped")
        tabs += [rrb.TimeSeriesView(origin=f"fusion/{q}", name=q) for q in quantities]
        tabs += [
            rrb.TimeSeriesView(origin=f"fusion/{q}", name=q)
            for q in ("fast", "fused_noise", "innovation")
        ]
        tabs += [
            rrb.Vertical(
                *(
                    rrb.TimeSeriesView(origin=f"fusion/{q}/{sensor}", name=q)
                    for q in ("likelihood", "vote", "noise")
                ),
                name=sensor,
            )
            for sensor in sensors
        ]
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


def size_report(path: Path) -> dict[str, int]:
    """Bytes per entity family (``world/<source>``, ``fusion/<quantity>``, ``error/<method>``;
    the first two path components) in a recording: the uncompressed Arrow size of its chunks,
    which is what the viewer holds in memory; the file itself is compressed."""
    sizes: dict[str, int] = {}
    for chunk in rrc.RrdReader(path).stream():
        family = "/".join(chunk.entity_path.strip("/").split("/")[:2]) or "/"
        sizes[family] = sizes.get(family, 0) + chunk.to_record_batch().nbytes
    return dict(sorted(sizes.items(), key=lambda kv: -kv[1]))


def record_session(
    session: Session,
    output: Path | None,
    options: RecordOptions,
    truth: Truth | None = None,
    live: LiveOptions | None = None,
) -> RecordSummary:
    """Record ``session`` into ``output`` (.rrd, written to a temporary file then renamed)
    and/or the live sinks of ``live``; with ``live.serve`` it returns after Ctrl-C."""
    if options.decimate < 1:
        raise KinlogError(f"--decimate must be at least 1, got {options.decimate}")
    live = live or LiveOptions()
    output = None if output is None else Path(output)
    if output is None and not live.any:
        raise KinlogError("nowhere to record to: give -o FILE.rrd, --spawn, --connect or --serve")
    start = time.perf_counter()
    plan = session.plan(options.body)
    rec = rr.RecordingStream(
        "kinlog", recording_id=f"kinlog-{session.manifest.name}", send_properties=True
    )
    sensors = [s.name for s in session.manifest.kinects]
    with ExitStack() as stack:
        tmp = None if output is None else stack.enter_context(atomic_path(output))
        try:
            sinks = ([rr.FileSink(tmp)] if tmp is not None else []) + live.sinks()
            rec.set_sinks(
                *sinks, default_blueprint=blueprint(sensors, truth is not None, options.diagnostics)
            )
            recorder = Recorder(session, plan, options, truth, rec)
            recorder.log_static()
            logged = recorder.run()
            if options.all_bodies:
                for body in plan.bodies.get("bodies", {}):
                    if body != plan.bodies.get("main"):
                        recorder.run_other_body(int(body))
            rec.flush()
            seconds = time.perf_counter() - start
            if live.serve:
                serve_until_interrupted(live.port)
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
    )
