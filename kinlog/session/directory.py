"""Capture sessions: a directory of converted sources plus ``session.toml``, ready for fusion.

``create_session`` converts each input (any format the converters read) into
``DIR/<name>.arrow`` and writes the manifest; ``open_session`` gives a :class:`Session`,
whose :meth:`Session.blocks` yields the observations on the reference's grid in the global
frame as arrays, a chunk of grid frames at a time (:meth:`Session.frames` one
``fusion.FrameGroup`` per frame), and :meth:`Session.run` fuses methods over them
(:meth:`Session.fuse` one method, frame by frame).

Sources are memory-mapped Arrow files: a chunk of frames is gathered with ``take`` from the
mapped columns, so memory stays bounded by the chunk, not the session.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import tomllib
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa

from converters.arrow_file import ArrowReader, write_arrow
from converters.registry import open_reader
from converters.schema import (
    COORDINATES,
    StreamMeta,
    positions_array,
    take_rows,
    tracking_array,
)
from converters.skeletons import AZURE_KINECT, KINECT_V2, SkeletonModel, joint_map
from fusion import (
    METHOD_NAMES,
    BlockResult,
    FrameBlock,
    FrameGroup,
    FusionConfig,
    FusionMethod,
    SensorGeometry,
    SmoothingMethod,
    StepResult,
    make_method,
)
from fusion.smoother import SmoothedTrack
from kinlog.errors import KinlogError
from kinlog.session.association import (
    Association,
    SensorRows,
    associate,
    torso_centres,
)
from kinlog.session.blocks import SessionBlock, ahead
from kinlog.session.clock import OffsetEstimate, offset_candidates, speed_signal
from kinlog.session.floor import Floor, estimate_floor
from kinlog.session.manifest import (
    Manifest,
    SourceSpec,
    check_name,
    load_manifest,
    rigid_transform,
)
from kinlog.session.placing import place
from kinlog.session.sync import (
    MAX_GAP_S,
    SourceFrames,
    SyncPlan,
    check_rate,
    plan_sync,
    session_times,
    source_frames,
)

# Grid frames gathered per chunk: large enough to amortise the per-chunk take, small enough
# that a chunk of five sensors' positions stays near 1 MB.
CHUNK_FRAMES = 1024
# Association labels are cached here, keyed by the manifest and the sources' size and mtime.
CACHE_DIR = ".kinlog"
ASSOCIATION_CACHE = "association.npz"
ASSOCIATION_VERSION = 3  # bump when the association rules change: old caches are ignored
CALIBRATED_ORIGINS = ("given", "calibration")


def fusion_model(models: list[SkeletonModel]) -> SkeletonModel:
    """The skeleton sensors are fused in: theirs if they agree; Kinect v2 for a mixed rig of
    Kinect v2 and Azure Kinect (through the documented map); anything else is refused."""
    names = {m.name for m in models}
    if len(names) == 1:
        return models[0]
    if names == {KINECT_V2.name, AZURE_KINECT.name}:
        return KINECT_V2
    raise KinlogError(
        f"cannot fuse skeleton models {' and '.join(sorted(names))}: only kinect_v2 and "
        "azure_kinect have a joint map between them"
    )


GATHERED = ("positions", "tracking_state")
"""The columns `SensorView.gather` reads of a source's rows."""


@dataclass(frozen=True)
class SensorView:
    """How one Kinect's rows become frame-group entries: joints mapped, then transformed."""

    spec: SourceSpec
    table: pa.Table
    joints: np.ndarray  # (J_fused,) source joint index feeding each fused joint

    def gather(
        self,
        rows: np.ndarray,
        local: bool = False,
        positions: np.ndarray | None = None,
        tracking: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, J, 3) float64 in the global frame (``local``: the sensor's own) and
        tracking (n, J) uint8 of ``rows`` (-1 entries are returned as NaN / not tracked),
        written into ``positions`` and ``tracking`` when given (a sensor's slice of a block:
        no copy into it afterwards), else into fresh arrays.

        One take of the two columns used (a take of every column copied the timestamps,
        frame numbers and body ids of each row too), then one compiled pass that picks,
        widens, moves and places each row (`kinlog.session.placing`)."""
        rows = np.asarray(rows)
        n, n_joints = len(rows), len(self.joints)
        if positions is None:
            positions = np.empty((n, n_joints, 3))
        if tracking is None:
            tracking = np.empty((n, n_joints), dtype=np.uint8)
        present = rows >= 0
        where = np.flatnonzero(present)
        if len(where) < n:
            positions[~present] = np.nan
            tracking[~present] = 0
        if len(where):
            taken = take_rows(self.table.select(GATHERED), rows[where])
            transform = np.eye(4) if local else self.spec.to_global
            place(positions_array(taken), tracking_array(taken), self.joints, where, transform,
                  positions, tracking)  # fmt: skip
        return positions, tracking


class Session:
    """An opened session directory: manifest, sources, sync and fusion."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self._manifest: Manifest = load_manifest(self.directory)
        self._tables: dict[str, tuple[StreamMeta, pa.Table]] = {}
        self._association: Association | None = None
        self._readers: list[ArrowReader] = []
        self._warned = False
        self.association_cached = False
        """Whether the last association came from the session's cache (no recomputation)."""

    @property
    def manifest(self) -> Manifest:
        """The session's manifest; setting it (new offsets, a calibration) redoes association."""
        return self._manifest

    @manifest.setter
    def manifest(self, manifest: Manifest) -> None:
        self._manifest = manifest
        self._association = None

    def source(self, name: str) -> tuple[StreamMeta, pa.Table]:
        """A source's metadata and its memory-mapped table (validated on first use)."""
        if name not in self._tables:
            spec = self.manifest.source(name)
            path = self.directory / spec.file
            if not path.is_file():
                raise KinlogError(
                    f"{self.directory / 'session.toml'}: source {name!r}: file "
                    f"{spec.file!r} not found in the session"
                )
            with ArrowReader(path) as reader:
                batches = []
                for batch in reader.batches():  # bounds-checked: each reads all its pages,
                    batches.append(batch)  # which are handed back batch by batch, so opening
                    reader.release_pages()  # a long file keeps one batch resident, not all
                table = pa.Table.from_batches(batches, schema=reader.schema)
                self._tables[name] = (reader.meta, table)
            self._readers.append(reader)
            if self._tables[name][0].skeleton.name != spec.skeleton:
                raise KinlogError(
                    f"{path}: holds skeleton {self._tables[name][0].skeleton.name!r}"
                    f", the manifest says {spec.skeleton!r}"
                )
        return self._tables[name]

    @cached_property
    def skeleton(self) -> SkeletonModel:
        """The skeleton the Kinects are fused in (see :func:`fusion_model`)."""
        return fusion_model([self.source(s.name)[0].skeleton for s in self.manifest.kinects])

    @property
    def reference_index(self) -> int:
        """Index of the reference among the Kinects: the sensor axis of frame groups."""
        return [s.name for s in self.manifest.kinects].index(self.manifest.reference)

    def sensors(self) -> list[SensorView]:
        """The Kinects in manifest order, each with its joint map into the fused skeleton."""
        views = []
        for spec in self.manifest.kinects:
            meta, table = self.source(spec.name)
            views.append(SensorView(spec, table, joint_map(meta.skeleton, self.skeleton)))
        return views

    def release_pages(self) -> None:
        """Hand the sources' read pages back to the OS page cache (see
        ``ArrowReader.release_pages``): chunked passes over a long session then hold one
        chunk of it in memory, not every page they have touched."""
        for reader in self._readers:
            reader.release_pages()

    def calibration_state(self) -> dict[str, str]:
        """Per Kinect: ``reference`` (the global frame itself), ``calibrated`` (its
        ``to_global`` was given or estimated) or ``uncalibrated`` (an identity placeholder,
        or a calibration refused for quality): the latter are left out of fusion."""
        reference = self.manifest.reference
        return {
            s.name: "reference" if s.name == reference
            else "calibrated" if s.origin in CALIBRATED_ORIGINS else "uncalibrated"
            for s in self.manifest.kinects
        }  # fmt: skip

    @property
    def uncalibrated(self) -> list[str]:
        """The Kinects not in the global frame (see `calibration_state`)."""
        return [n for n, state in self.calibration_state().items() if state == "uncalibrated"]

    @property
    def calibrated(self) -> bool:
        """Whether every Kinect is in the global frame: the reference (a single Kinect) and
        every other one with a given or estimated transform. Per sensor: `calibration_state`."""
        return not self.uncalibrated

    def readiness_warning(self) -> str | None:
        """One line saying why fusion of this session is not what it seems, or None: the
        uncalibrated Kinects of a multi-sensor session are left out of fusion."""
        missing = self.uncalibrated
        if not missing:
            return None
        return (
            f"warning: session {self.manifest.name!r}: {', '.join(missing)} "
            f"{'is' if len(missing) == 1 else 'are'} not calibrated and left out of fusion "
            f"({len(self.manifest.kinects) - len(missing)} of {len(self.manifest.kinects)} "
            "Kinects fused); run 'kinlog calibrate'"
        )

    def warn_if_not_ready(self) -> None:
        """Print `readiness_warning` on stderr, once per opened session."""
        message = self.readiness_warning()
        if message and not self._warned:
            print(message, file=sys.stderr)
            self._warned = True

    def coverage(self, plan: SyncPlan | None = None) -> dict[str, object]:
        """The fused body's observed share of the take (``SyncPlan.coverage``): the span is
        the first mocap source's (first to last row), else every Kinect row's; observed
        frames count calibrated Kinects only (what fusion uses)."""
        plan = plan or self.plan()
        specs = self.manifest.mocap[:1] or self.manifest.kinects
        firsts, lasts = [], []
        for spec in specs:
            ts = session_times(spec.name, self.source(spec.name)[1].column("timestamp_ns")
                               .to_numpy(), spec.clock_offset_ns)  # fmt: skip
            if len(ts):
                firsts.append(int(ts.min()))
                lasts.append(int(ts.max()))
        name = specs[0].name
        what = ("sources" if not self.manifest.mocap
                else "mocap" if name == "mocap" else f"mocap {name}")  # fmt: skip
        if not firsts:
            return {"span": what, "span_s": 0.0, "span_frames": 0, "observed_frames": 0,
                    "share": 0.0}  # fmt: skip
        usable = np.array([st != "uncalibrated" for st in self.calibration_state().values()])
        return plan.coverage((min(firsts), max(lasts)), what, usable)

    def floor(self, plan: SyncPlan | None = None) -> Floor | None:
        """The floor plane and up direction: the manifest's (``[floor]``, written by
        ``kinlog calibrate``), else estimated from the data now (not saved; computed once per
        opened session); None when the session shows no tracked feet. ``plan``: the main
        subject's plan (``self.plan()``), when the caller has computed it already."""
        if self.manifest.floor:
            return Floor.from_toml(self.manifest.floor)
        if not hasattr(self, "_floor_estimate"):
            self._floor_estimate = self.estimate_floor(save=False, plan=plan)
        return self._floor_estimate

    def estimate_floor(self, save: bool = True, plan: SyncPlan | None = None) -> Floor | None:
        """Estimate the floor from the data (``kinlog.session.floor``) and, with ``save``,
        store it in the manifest; None when the session has no tracked feet. ``plan`` as for
        `floor`."""
        floor = estimate_floor(self, plan)
        if floor is not None and save:
            self.manifest = replace(self.manifest, floor=floor.to_toml())
            self.manifest.save(self.directory)
        return floor

    @property
    def max_gap_s(self) -> float:
        """Sync's gap bound: the manifest's ``max_gap_s``, else `MAX_GAP_S`."""
        return self.manifest.max_gap_s or MAX_GAP_S

    def _association_key(self) -> str:
        """What the association depends on: the reference, every Kinect's file, offset,
        transform and its source, and each file's size and mtime (a replaced or edited
        file, a new offset or calibration: a new key)."""
        m = self.manifest  # as in memory: a manifest set but not saved keys differently
        parts = [f"v{ASSOCIATION_VERSION}", m.reference, json.dumps(
            [[s.name, s.file, s.clock_offset_ns, s.to_global.tolist(), s.origin]
             for s in m.kinects])]  # fmt: skip
        for spec in self.manifest.kinects:
            self.source(spec.name)  # validates: a missing file is a one-line error
            stat = (self.directory / spec.file).stat()
            parts.append(f"{spec.name}:{spec.file}:{stat.st_size}:{stat.st_mtime_ns}")
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()

    def _cached_association(self, key: str) -> Association | None:
        path = self.directory / CACHE_DIR / ASSOCIATION_CACHE
        try:
            with np.load(path) as data:
                if str(data["key"]) != key:
                    return None
                bounds = np.cumsum(data["lengths"])[:-1]
                labels = list(np.split(data["labels"], bounds))
                counts = Counter(dict(zip(data["bodies"].tolist(), data["counts"].tolist(),
                                          strict=True)))  # fmt: skip
        except (OSError, KeyError, ValueError):
            return None
        if [len(x) for x in labels] != [self.source(s.name)[1].num_rows
                                        for s in self.manifest.kinects]:  # fmt: skip
            return None
        return Association(labels, counts)

    def _store_association(self, key: str, association: Association) -> None:
        """Save the labels for the next command; a read-only session just recomputes."""
        folder = self.directory / CACHE_DIR
        try:
            folder.mkdir(exist_ok=True)
            tmp = folder / f".{ASSOCIATION_CACHE}.{os.getpid()}.npz"
            bodies = sorted(association.observations)
            np.savez(
                tmp,
                key=np.array(key),
                lengths=np.array([len(x) for x in association.labels], dtype=np.int64),
                labels=np.concatenate(association.labels or [np.zeros(0, np.int64)]),
                bodies=np.array(bodies, dtype=np.int64),
                counts=np.array([association.observations[b] for b in bodies], dtype=np.int64),
            )
            tmp.replace(folder / ASSOCIATION_CACHE)
        except OSError:
            pass

    def association(self) -> Association:
        """Fused body ids of every row (see ``kinlog.session.association``): computed once
        per manifest and source files, and cached in ``DIR/.kinlog/association.npz`` so
        sync, fuse, record and evaluate share one computation."""
        if self._association is not None:
            return self._association
        key = self._association_key()
        cached = self._cached_association(key)
        self.association_cached = cached is not None
        if cached is not None:
            self._association = cached
            return cached
        reference = self.source(self.manifest.reference)
        ref_spec = self.manifest.source(self.manifest.reference)
        ref_ts = session_times(ref_spec.name, reference[1].column("timestamp_ns").to_numpy(),
                               ref_spec.clock_offset_ns)  # fmt: skip
        if len(ref_ts) < 2 and not reference[0].rate_hz:
            raise KinlogError(f"reference {ref_spec.name!r} has too few frames for a rate")
        rate = check_rate(reference[0].rate_hz or 1e9 / float(np.median(np.diff(np.sort(ref_ts)))),
                          f"reference {ref_spec.name!r}")  # fmt: skip
        start = int(ref_ts.min()) if len(ref_ts) else 0
        state = self.calibration_state()
        rows = []
        for s, spec in enumerate(self.manifest.kinects):
            _, table = self.source(spec.name)
            ts = session_times(spec.name, table.column("timestamp_ns").to_numpy(),
                               spec.clock_offset_ns)  # fmt: skip
            torso = torso_centres(table, self.skeleton_of(spec.name).torso, spec.to_global)
            self.release_pages()
            rows.append(
                SensorRows(
                    spec.name,
                    np.floor((ts - start) * (rate / 1e9) + 0.5).astype(np.int64),
                    table.column("body_id").to_numpy(),
                    torso,
                    0 if state[spec.name] != "uncalibrated" else s + 1,
                )
            )
        self._association = associate(rows, 1 / rate)
        self._store_association(key, self._association)
        return self._association

    def skeleton_of(self, name: str) -> SkeletonModel:
        """The skeleton model of source ``name`` (as converted, before any joint map)."""
        return self.source(name)[0].skeleton

    def plan(self, body: int | None = None) -> SyncPlan:
        """The sync plan: every Kinect's frames of one fused body matched to the grid.

        ``body`` is a fused body id (``kinlog sync --json`` lists them); by default the
        main subject. Rows of the other bodies count as unmatched, "other body".
        """
        association = self.association()
        fused = association.main if body is None else body
        if body is not None and body not in association.observations:
            known = ", ".join(str(b) for b in sorted(association.observations))
            raise KinlogError(f"no fused body {body}; the session has bodies {known}")
        frames: list[SourceFrames] = []
        for s, spec in enumerate(self.manifest.kinects):
            _, table = self.source(spec.name)
            frames.append(
                source_frames(
                    spec.name,
                    table,
                    spec.clock_offset_ns,
                    fused,
                    select=association.labels[s] == fused,
                )
            )
        rate = self.source(self.manifest.reference)[0].rate_hz
        plan = plan_sync(frames, self.reference_index, rate, self.max_gap_s)
        plan.bodies = association.to_dict()
        return plan

    def estimate_offsets(self, body: int | None = None) -> dict[str, OffsetEstimate]:
        """Each non-reference Kinect's clock offset to the reference, from the motion (see
        ``kinlog.session.clock``); the reference keeps its manifest offset. Does not save."""
        return {n: c[0] for n, c in self.offset_candidates(body, 1).items()}

    def offset_candidates(
        self, body: int | None = None, count: int = 3
    ) -> dict[str, list[OffsetEstimate]]:
        """Per non-reference Kinect, the ``count`` best clock offsets to the reference
        (``kinlog.session.clock.offset_candidates``), best correlation first."""
        signals = {}
        for spec in self.manifest.kinects:
            _, table = self.source(spec.name)
            frames = source_frames(spec.name, table, 0, body)
            if len(frames.times_ns) < 2:
                raise KinlogError(
                    f"source {spec.name!r} has too few frames to estimate its clock offset"
                )
            signals[spec.name] = (frames.times_ns, speed_signal(table, frames))
        reference = self.manifest.source(self.manifest.reference)
        ref_signal = signals.pop(reference.name)
        ref_signal = (ref_signal[0] + reference.clock_offset_ns, ref_signal[1])
        return {n: offset_candidates(ref_signal, sig, count) for n, sig in signals.items()}

    def set_offsets(self, offsets: dict[str, int]) -> None:
        """Store clock offsets (ns) in the manifest and save it."""
        manifest = self.manifest
        for name, offset in offsets.items():
            manifest = manifest.with_source(
                replace(manifest.source(name), clock_offset_ns=int(offset))
            )
        manifest.save(self.directory)
        self.manifest = manifest

    def frames(
        self,
        plan: SyncPlan | None = None,
        chunk: int = CHUNK_FRAMES,
        first: int = 0,
        stop_at: int | None = None,
        calibrated_only: bool = False,
    ) -> Iterator[FrameGroup]:
        """Frame groups on the grid frames [first, stop_at), in order, in the global frame:
        the per-frame view of `blocks` (chunked reads). ``calibrated_only`` (what `run`
        fuses): uncalibrated Kinects (`calibration_state`) are never valid, their frame not
        being the global one."""
        for block in self.blocks(plan, chunk, first, stop_at, calibrated_only):
            yield from block.groups

    def blocks(
        self,
        plan: SyncPlan | None = None,
        chunk: int = CHUNK_FRAMES,
        first: int = 0,
        stop_at: int | None = None,
        calibrated_only: bool = False,
    ) -> Iterator[SessionBlock]:
        """The grid frames [first, stop_at) as blocks of at most ``chunk`` frames (starting
        at ``first``, every ``chunk`` frames), each block's observations gathered from the
        mapped sources with one take per sensor, as arrays: what `run` fuses, without
        results. ``calibrated_only`` as in `frames`."""
        plan = plan or self.plan()
        sensors = self.sensors()
        usable = np.array([not calibrated_only or st != "uncalibrated"
                           for st in self.calibration_state().values()])  # fmt: skip
        end = plan.grid.frames if stop_at is None else min(stop_at, plan.grid.frames)
        for start in range(first, end, chunk):
            stop = min(start + chunk, end)
            positions = np.empty((stop - start, len(sensors), self.skeleton.n_joints, 3))
            tracking = np.empty(positions.shape[:3], dtype=np.uint8)
            for s, view in enumerate(sensors):  # straight into the sensor's slice
                view.gather(plan.rows[s, start:stop], positions=positions[:, s],
                            tracking=tracking[:, s])  # fmt: skip
            valid = ((plan.rows[:, start:stop] >= 0) & usable[:, None]).T[:, :, None] & (
                tracking > 0
            )
            self.release_pages()
            times = plan.grid.times(start, stop).astype(np.int64, copy=False)
            yield SessionBlock(start, FrameBlock(times, positions, tracking, valid))

    def geometry(self) -> SensorGeometry:
        """The rig as fusion needs it for swap correction and the adaptive vote threshold:
        each Kinect's position and optical axis in the global frame (from ``to_global`` and
        its coordinate convention), and the fused skeleton's left/right pairs and torso."""
        positions, axes = [], []
        for spec in self.manifest.kinects:
            convention = COORDINATES[self.source(spec.name)[0].coordinates]
            forward = np.array(
                [axis == "forward" for axis in (convention.x, convention.y, convention.z)],
                dtype=float,
            )
            positions.append(spec.to_global[:3, 3])
            axes.append(spec.to_global[:3, :3] @ forward)
        return SensorGeometry(
            np.array(self.skeleton.left_right),
            np.array(self.skeleton.torso),
            np.array(positions),
            np.array(axes),
            np.array(self.skeleton.bones, dtype=np.int64).reshape(-1, 2),
            np.array(
                [b for b in self.skeleton.bones if "foot" in self.skeleton.joints[b[1]].lower()],
                dtype=np.int64,
            ).reshape(-1, 2),
        )

    def method(self, name: str = "default", config: FusionConfig | None = None) -> FusionMethod:
        """Fusion method ``name`` (a docs/method.md name) built for this session: its sensors,
        fused skeleton, reference and geometry. One place, so fuse, record and evaluate
        run the same thing."""
        geometry = (
            self.geometry() if len(self.manifest.kinects) - len(self.uncalibrated) > 1 else None
        )
        return make_method(
            name,
            config or FusionConfig(),
            len(self.manifest.kinects),
            self.skeleton.n_joints,
            self.reference_index,
            geometry,
        )

    def run(
        self,
        methods: Sequence[str] | Mapping[str, FusionConfig] | str = "default",
        config: FusionConfig | None = None,
        plan: SyncPlan | None = None,
        chunk: int = CHUNK_FRAMES,
    ) -> Iterator[SessionBlock]:
        """The one session pipeline: every method in ``methods`` fused over the grid in
        lockstep, yielded a block of at most ``chunk`` grid frames at a time.

        ``methods`` is one method name, several (all with ``config``, default
        `FusionConfig()`), or a mapping of name to its own config. Each block holds the
        frames' observations (a `FrameBlock`) and, per method, its results over them (a
        `BlockResult`: the kernel's own arrays; ``groups`` and ``results`` give them frame by
        frame), so fuse, record, evaluate and export all see the same results. A smoothing
        method (``smoothed``) is handled here and nowhere else: it is run forward once over
        the whole session first, and its smoothed estimate replaces the forward one in every
        block it yields (its track costs O(frames x joints); every other method's memory is
        one block).

        The next block is gathered and fused in a background thread while the caller works
        on this one (`ahead`: the kernels release the GIL), one block ahead at most; the
        first block, and with it every start-up check and warning, is made in the caller's
        thread, and an error in the background is raised at the block it stopped at."""
        return ahead(self._run(methods, config, plan, chunk))

    def _run(
        self,
        methods: Sequence[str] | Mapping[str, FusionConfig] | str,
        config: FusionConfig | None,
        plan: SyncPlan | None,
        chunk: int,
    ) -> Iterator[SessionBlock]:
        """`run`'s blocks, made in the thread that asks for them."""
        configs = _method_configs(methods, config)
        plan = plan or self.plan()
        self.warn_if_not_ready()
        for first, stop in plan.grid.segment_bounds():
            yield from self._run_segment(configs, plan, chunk, first, stop)

    def _run_segment(
        self, configs: dict[str, FusionConfig], plan: SyncPlan, chunk: int, first: int,
        stop: int,
    ) -> Iterator[SessionBlock]:  # fmt: skip
        """`run` over one grid segment [first, stop): methods built afresh (a filter does
        not bridge a gap in the clocks), the smoother's pass over this segment alone."""
        steps = {m: self.method(m, c) for m, c in configs.items()}
        tracks: dict[str, SmoothedTrack] = {}
        for name, step in steps.items():
            if isinstance(step, SmoothingMethod):
                for block in self.blocks(plan, chunk, first, stop, calibrated_only=True):
                    step.run_block(block.observations)
                if stop > first:
                    tracks[name] = step.finish()
                steps[name] = self.method(name, configs[name])
        usable = np.array([st != "uncalibrated" for st in self.calibration_state().values()])
        for block in self.blocks(plan, chunk, first, stop):
            yield _fused_block(block, steps, tracks, first, usable)

    def fuse(
        self,
        method: str = "default",
        config: FusionConfig | None = None,
        plan: SyncPlan | None = None,
    ) -> Iterator[tuple[FrameGroup, StepResult]]:
        """Fusion ``method`` over the session, one ``(group, result)`` per grid frame: the
        per-frame view of `run` for a single method."""
        for block in self.run(method, config, plan):
            yield from zip(block.groups, block.results[method], strict=True)


def _method_configs(
    methods: Sequence[str] | Mapping[str, FusionConfig] | str, config: FusionConfig | None
) -> dict[str, FusionConfig]:
    """Method name -> config for `Session.run`, unknown names refused before any work."""
    if isinstance(methods, str):
        methods = [methods]
    configs = (
        dict(methods)
        if isinstance(methods, Mapping)
        else {m: config or FusionConfig() for m in methods}
    )
    unknown = [m for m in configs if m not in METHOD_NAMES]
    if unknown:
        raise KinlogError(f"unknown method {unknown[0]!r}; known: {', '.join(METHOD_NAMES)}")
    if not configs:
        raise KinlogError("no fusion method given")
    return configs


def _fused_block(
    block: SessionBlock,
    steps: Mapping[str, FusionMethod],
    tracks: Mapping[str, SmoothedTrack],
    segment_start: int = 0,
    usable: np.ndarray | None = None,
) -> SessionBlock:
    """One block of `Session.run`: every method fused over ``block`` in one compiled call
    (``run_block``; the ``usable`` sensors' observations only, the block keeping every
    sensor's, as observed); a smoothing method's estimate taken from its track of the
    segment starting at ``segment_start``, the whole block at once."""
    observed = block.observations
    fused = observed
    if usable is not None and not usable.all():
        fused = observed._replace(valid=observed.valid & usable[None, :, None])
    arrays: dict[str, BlockResult] = {}
    for name, step in steps.items():
        out = step.run_block(fused)
        if name in tracks:
            out = tracks[name].replace_block(block.start - segment_start, out)
        arrays[name] = out
    return SessionBlock(block.start, observed, arrays)


def session_summary(session: Session) -> dict[str, object]:
    """The manifest as ``inspect`` reports it, with each Kinect's calibration state and
    which source files lie outside the session folder."""
    m = session.manifest
    state = session.calibration_state()
    return {
        "name": m.name,
        "reference": m.reference,
        "skeleton": session.skeleton.name,
        "sources": {
            s.name: {
                "role": s.role,
                "file": s.file,
                "skeleton": s.skeleton,
                "clock_offset_ns": s.clock_offset_ns,
                "to_global": s.to_global.tolist(),
                "transform_source": s.origin,
                "calibration_state": state.get(s.name, "mocap"),
                "outside_session": s.external,
                "joint_map": s.joint_map,
            }
            for s in m.sources
        },
        "calibration": state,
        "calibrated": session.calibrated,
        "floor": m.floor or None,
        "manifest_version": m.version,
    }


def open_session(directory: str | Path) -> Session:
    """Open a session directory (validates the manifest; sources load on first use)."""
    return Session(directory)


def load_calibration(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Known extrinsics: a TOML or JSON table ``{sensor: 4x4 | {matrix} | {rotation,
    translation}}`` mapping each sensor's frame to the global (reference) frame."""
    try:
        text = path.read_text(encoding="utf-8")
        doc = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (OSError, ValueError) as err:
        raise KinlogError(f"{path}: cannot read calibration: {err}") from err
    unknown = sorted(set(doc) - set(names))
    if unknown:
        raise KinlogError(
            f"{path}: calibration for unknown sensor {unknown[0]!r} (sensors: {', '.join(names)})"
        )
    return {name: rigid_transform(value, f"{path}: {name}") for name, value in doc.items()}


def create_session(
    directory: str | Path,
    kinects: list[tuple[str, Path]],
    mocap: list[tuple[str, Path]] | None = None,
    reference: str | None = None,
    calibration: Path | None = None,
    name: str | None = None,
    orientations: Mapping[str, Path] | None = None,
) -> Session:
    """Convert the inputs into a new session directory; all or nothing.

    ``orientations`` maps a source name to its orientation file (Azure Kinect CSV exports
    keep orientations in a file of their own), merged at conversion. The directory is
    assembled under a temporary name beside the target and renamed at the end, so a failed
    conversion leaves no half-made session.
    """
    target = Path(directory)
    inputs = [(n, p, "kinect") for n, p in kinects] + [(n, p, "mocap") for n, p in mocap or []]
    names = [n for n, _, _ in inputs]
    if not kinects:
        raise KinlogError("a session needs at least one --kinect NAME=FILE")
    for n in names:
        check_name(n, "session create")
    if len(set(names)) < len(names):
        raise KinlogError(f"source names must be unique, got {', '.join(names)}")
    reference = reference or kinects[0][0]
    if reference not in [n for n, _ in kinects]:
        raise KinlogError(f"--reference {reference!r} is not one of the --kinect names")
    extrinsics = load_calibration(calibration, names) if calibration else {}
    orientations = dict(orientations or {})
    unknown = sorted(set(orientations) - set(names))
    if unknown:
        raise KinlogError(
            f"--orientations for unknown source {unknown[0]!r} (sources: {', '.join(names)})"
        )
    with new_session_directory(target) as staging:
        specs = [
            _convert_source(staging, n, p, role, extrinsics.get(n), orientations.get(n))
            for n, p, role in inputs
        ]
        Manifest(name or target.name, reference, tuple(specs)).save(staging)
    return Session(target)


@contextmanager
def new_session_directory(target: Path) -> Iterator[Path]:
    """A staging folder beside ``target``, renamed to it when the block succeeds and removed
    when it fails, so a session appears whole or not at all; ``target`` must be new or
    empty."""
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise KinlogError(f"{target}: exists and is not empty; choose a new session directory")
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    umask = os.umask(0)
    os.umask(umask)
    staging.chmod(0o777 & ~umask)  # mkdtemp makes 0700; the session gets the usual mode
    try:
        yield staging
        if target.exists():
            target.rmdir()
        staging.rename(target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _convert_source(
    folder: Path,
    name: str,
    path: Path,
    role: str,
    to_global: np.ndarray | None,
    orientations: Path | None = None,
) -> SourceSpec:
    """Convert one input into ``folder/<name>.arrow`` (with its orientation export, for an
    Azure CSV); its transform is ``given`` when the calibration file had it, else an
    identity placeholder."""
    target = (folder / f"{name}.arrow").resolve()
    if target.parent != folder.resolve():
        raise KinlogError(f"source {name!r} would be written outside the session folder")
    with open_reader(path, source=name, orientations=orientations) as reader:
        write_arrow(target, reader.schema, reader.batches(), reader.report)
        skeleton = reader.meta.skeleton.name
    return SourceSpec(name, role, f"{name}.arrow", skeleton,  # type: ignore[arg-type]
                      np.eye(4) if to_global is None else to_global,
                      transform_source="identity" if to_global is None else "given")  # fmt: skip
