"""The records the kernel reads and writes, by field name: a block of frames in (`FrameBlock`),
every intermediate of it out (`BlockResult`), the filter state carried between blocks
(`FilterState`), the rig (`Rig`) and the constants (`KernelParams`, built by `kernel_params`).

They are `typing.NamedTuple`s of numpy arrays because numba passes those to compiled code as
they are, fields by name; the methods on them run in Python only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from fusion.config import BONE_LENGTH_SOURCES, FusionConfig
from fusion.errors import FusionError
from fusion.frames import FrameGroup
from fusion.geometry import SensorGeometry
from fusion.result import StepResult

NEVER_NS = np.iinfo(np.int64).min // 2
"""Last-seen time of a joint never observed: far enough in the past that any gap exceeds the
re-initialisation limit, near enough that ``t_ns - NEVER_NS`` cannot overflow int64."""


class FrameBlock(NamedTuple):
    """A block of n frame groups of one body, S sensors, J joints (the frame contract of
    `FrameGroup`, stacked): what `run_block` of every method takes."""

    t_ns: np.ndarray
    """(n,) int64 grid time of each frame, ns, on the session clock."""
    positions: np.ndarray
    """(n, S, J, 3) float64 joint positions in the global frame, m (NaN where invalid)."""
    tracking_state: np.ndarray
    """(n, S, J) uint8 `TrackingState` values."""
    valid: np.ndarray
    """(n, S, J) bool: the sensor contributed this joint to the frame."""

    @classmethod
    def from_groups(cls, groups: Sequence[FrameGroup]) -> FrameBlock:
        """The frame groups ``groups`` (at least one, all of one shape) stacked into a block."""
        if not groups:
            raise FusionError("a frame block needs at least one frame group")
        return cls(
            t_ns=np.array([g.t_ns for g in groups], dtype=np.int64),
            positions=np.stack([g.positions for g in groups]).astype(np.float64, copy=False),
            tracking_state=np.stack([g.tracking_state for g in groups]).astype(
                np.uint8, copy=False
            ),
            valid=np.stack([g.valid for g in groups]).astype(np.bool_, copy=False),
        )

    @classmethod
    def from_group(cls, group: FrameGroup) -> FrameBlock:
        """One frame group as a block of one frame (views where the arrays allow)."""
        return cls(
            t_ns=np.array([group.t_ns], dtype=np.int64),
            positions=group.positions[None],
            tracking_state=group.tracking_state[None],
            valid=group.valid[None],
        )

    @property
    def n_frames(self) -> int:
        """n, the number of frames (``len`` is the tuple's: 4 fields)."""
        return int(self.t_ns.shape[0])

    def group(self, k: int) -> FrameGroup:
        """Frame ``k`` as a `FrameGroup` (views)."""
        return FrameGroup(
            int(self.t_ns[k]), self.positions[k], self.tracking_state[k], self.valid[k]
        )


def checked_block(block: FrameBlock, n_sensors: int, n_joints: int) -> FrameBlock:
    """``block`` in the kernel's fixed types (int64, float64, uint8, bool, C order, writeable:
    copies only where it is not already), or `FusionError` if its shapes do not fit a method
    built for ``n_sensors`` sensors and ``n_joints`` joints."""
    try:
        n = block.t_ns.shape[0]
        shapes_fit = (
            block.t_ns.shape == (n,)
            and block.positions.shape == (n, n_sensors, n_joints, 3)
            and block.tracking_state.shape == (n, n_sensors, n_joints)
            and block.valid.shape == (n, n_sensors, n_joints)
        )
    except AttributeError as err:
        raise FusionError("FrameBlock fields must be numpy arrays") from err
    if not shapes_fit:
        raise FusionError(
            f"frame block has positions {block.positions.shape}, tracking_state "
            f"{block.tracking_state.shape}, valid {block.valid.shape}, t_ns {block.t_ns.shape}; "
            f"the method was built for (n, {n_sensors}, {n_joints}[, 3])"
        )
    return FrameBlock(
        t_ns=fixed_type(block.t_ns, np.int64),
        positions=fixed_type(block.positions, np.float64),
        tracking_state=fixed_type(block.tracking_state, np.uint8),
        valid=fixed_type(block.valid, np.bool_),
    )


def fixed_type(array: np.ndarray, dtype: type) -> np.ndarray:
    """``array`` itself if it is C-contiguous, writeable and of ``dtype``, else such a copy: one
    array type per field, so the kernel compiles once."""
    if array.dtype == dtype and array.flags.c_contiguous and array.flags.writeable:
        return array
    return np.array(array, dtype=dtype, order="C")


def constant(like: np.ndarray, value: object) -> np.ndarray:
    """A read-only array of ``like``'s shape and type holding ``value`` everywhere, in the
    memory of one element (all strides 0): an intermediate a method does not compute. Writing
    into it raises."""
    return np.broadcast_to(np.array(value, dtype=like.dtype), like.shape)


class BlockResult(NamedTuple):
    """Every intermediate of a block of n frames, by name: the fields of `StepResult`, each with
    a leading frame axis (shapes: n frames, S sensors, J joints; see `StepResult` for what
    each means). No other live result shares an array with it (`fusion.runner.OutputPool`),
    except the read-only constant arrays of the intermediates a method does not compute
    (`absent`); `frame` views one frame as a `StepResult`."""

    t_ns: np.ndarray
    """(n,) int64."""
    dt_s: np.ndarray
    """(n,) float64."""
    d2: np.ndarray
    """(n, S, J) float64."""
    likelihood: np.ndarray
    """(n, S, J) float64."""
    vote: np.ndarray
    """(n, S, J) int8."""
    likelihood_noise: np.ndarray
    """(n, S, J) float64."""
    noise: np.ndarray
    """(n, S, J) float64."""
    fast: np.ndarray
    """(n, J) bool."""
    theta: np.ndarray
    """(n, S, J) float64."""
    swapped: np.ndarray
    """(n, S) bool."""
    fused_measurement: np.ndarray
    """(n, J, 3) float64."""
    fused_noise: np.ndarray
    """(n, J) float64."""
    innovation: np.ndarray
    """(n, J, 3) float64."""
    position: np.ndarray
    """(n, J, 3) float64."""
    velocity: np.ndarray
    """(n, J, 3) float64."""
    position_variance: np.ndarray
    """(n, J) float64."""
    velocity_variance: np.ndarray
    """(n, J) float64."""
    position_velocity_covariance: np.ndarray
    """(n, J) float64."""
    reinitialised: np.ndarray
    """(n, J) bool."""
    process_noise: np.ndarray
    """(n, J) float64."""
    recovered: np.ndarray
    """(n, J) bool."""
    predicted: np.ndarray
    """(n, J) bool."""
    bone_length: np.ndarray
    """(n, J) float64."""
    mirror_recovered: np.ndarray
    """(n, J) bool."""

    @classmethod
    def empty(
        cls, n_frames: int, n_sensors: int, n_joints: int,
        absent: Mapping[str, object] | None = None,
    ) -> BlockResult:  # fmt: skip
        """Uninitialised arrays for the kernel to fill (it writes every entry of every field),
        but for the fields named in ``absent``, which a method does not compute: those are
        its value (NaN, 0 or False) as a read-only constant array of the field's shape and
        type, which takes no memory and no time to fill (`constant`)."""
        fresh = cls._empty(n_frames, n_sensors, n_joints)
        if not absent:
            return fresh
        return fresh._replace(**{name: constant(getattr(fresh, name), absent[name])
                                 for name in absent})  # fmt: skip

    @classmethod
    def _empty(cls, n_frames: int, n_sensors: int, n_joints: int) -> BlockResult:
        per_observation = (n_frames, n_sensors, n_joints)
        per_joint, per_joint_3d = (n_frames, n_joints), (n_frames, n_joints, 3)
        return cls(
            t_ns=np.empty(n_frames, dtype=np.int64),
            dt_s=np.empty(n_frames),
            d2=np.empty(per_observation),
            likelihood=np.empty(per_observation),
            vote=np.empty(per_observation, dtype=np.int8),
            likelihood_noise=np.empty(per_observation),
            noise=np.empty(per_observation),
            fast=np.empty(per_joint, dtype=np.bool_),
            theta=np.empty(per_observation),
            swapped=np.empty((n_frames, n_sensors), dtype=np.bool_),
            fused_measurement=np.empty(per_joint_3d),
            fused_noise=np.empty(per_joint),
            innovation=np.empty(per_joint_3d),
            position=np.empty(per_joint_3d),
            velocity=np.empty(per_joint_3d),
            position_variance=np.empty(per_joint),
            velocity_variance=np.empty(per_joint),
            position_velocity_covariance=np.empty(per_joint),
            reinitialised=np.empty(per_joint, dtype=np.bool_),
            process_noise=np.empty(per_joint),
            recovered=np.empty(per_joint, dtype=np.bool_),
            predicted=np.empty(per_joint, dtype=np.bool_),
            bone_length=np.empty(per_joint),
            mirror_recovered=np.empty(per_joint, dtype=np.bool_),
        )

    @property
    def n_frames(self) -> int:
        """n, the number of frames (``len`` is the tuple's: the number of fields)."""
        return int(self.t_ns.shape[0])

    def frame(self, k: int) -> StepResult:
        """Frame ``k`` as a `StepResult` whose arrays are views into this block (every field
        after t_ns and dt_s by its name, as `frame_arrays` gives them for all frames)."""
        views = {name: getattr(self, name)[k] for name in self._fields[2:]}
        return StepResult(t_ns=int(self.t_ns[k]), dt_s=float(self.dt_s[k]), **views)

    def as_dict(self) -> dict[str, np.ndarray]:
        """Every field by name."""
        return {name: getattr(self, name) for name in self._fields}

    def frame_arrays(self) -> list[dict[str, np.ndarray]]:
        """Per frame, the array fields of its `StepResult` by name (views; not t_ns and dt_s,
        which a `StepResult` holds as Python numbers): every frame's at once, which costs a
        fraction of `frame` per frame."""
        names = self._fields[2:]
        rows = zip(*(list(getattr(self, name)) for name in names), strict=True)
        return [dict(zip(names, views, strict=True)) for views in rows]


class FilterState(NamedTuple):
    """What a filtered method carries from frame to frame (and block to block): per joint the
    posterior (position, velocity and the per-axis covariance entries pp, pv, vv, the same for
    the three axes), when it was last observed and whether ever, the frame clock, and the
    ``gated`` baseline's count of consecutive frames with nothing accepted, and what the
    adaptive rules learn: each joint's process noise and smoothed NIS, the frames in a row its
    sensors agreed among themselves but not with the prediction (track recovery) and the
    learned length of its bone to its parent (skeleton-aware coasting)."""

    position: np.ndarray
    """(J, 3) float64, m: the posterior between frames, the prediction within one."""
    velocity: np.ndarray
    """(J, 3) float64, m/s; stays 0 with the position model."""
    pp: np.ndarray
    """(J,) float64 position variance per axis, m^2."""
    pv: np.ndarray
    """(J,) float64 position-velocity covariance per axis, m^2/s (0 with the position model)."""
    vv: np.ndarray
    """(J,) float64 velocity variance per axis, (m/s)^2 (0 with the position model)."""
    last_seen_ns: np.ndarray
    """(J,) int64 time the joint was last observed, ns (`NEVER_NS` if never)."""
    initialised: np.ndarray
    """(J,) bool: the joint has been observed at least once, so it has an estimate."""
    clock: np.ndarray
    """(2,) int64: [1 once a frame was seen, else 0; time of the last frame, ns]."""
    rejected: np.ndarray
    """(J,) int64 frames in a row the joint was observed and the gate accepted nothing."""
    q: np.ndarray
    """(J,) float64 process noise q_accel of each joint's next prediction with adaptive
    process noise, m^2/s^3 (``adaptive_q_start`` at first; unread without it)."""
    nis: np.ndarray
    """(J,) float64 exponentially smoothed normalised innovation squared, per axis (1 is what
    the model expects)."""
    disagreed: np.ndarray
    """(J,) int64 frames in a row the joint's sensors agreed among themselves and none with the
    prediction (track recovery)."""
    bone_length: np.ndarray
    """(J,) float64 learned length L of the bone to the parent joint, m (docs/method.md "Bone
    lengths", ``bone_length_source``); NaN until first measured, and for a root."""
    bone_mean: np.ndarray
    """(J,) float64 robust running mean m of the bone's measured lengths, m (NaN before the
    first; not with ``fused_median``)."""
    bone_spread: np.ndarray
    """(J,) float64 running mean v of the squared deviations of the lengths from m, m^2: the
    noise that the learned length L = sqrt(m^2 - 2 v) is corrected for."""
    bone_samples: np.ndarray
    """(J,) int64 frames the bone was measured in (n, of the running means' gains)."""
    mirrored: np.ndarray
    """(1,) int64 frames in a row the feet showed the body facing against the predicted torso
    (facing recovery)."""

    @classmethod
    def start(cls, config: FusionConfig, n_joints: int) -> FilterState:
        """The state before the first frame: every joint unseen, at the initial variances."""
        constant_velocity = config.motion_model == "constant_velocity"
        return cls(
            position=np.zeros((n_joints, 3)),
            velocity=np.zeros((n_joints, 3)),
            pp=np.full(n_joints, config.initial_position_variance),
            pv=np.zeros(n_joints),
            vv=np.full(n_joints, config.initial_velocity_variance if constant_velocity else 0.0),
            last_seen_ns=np.full(n_joints, NEVER_NS, dtype=np.int64),
            initialised=np.zeros(n_joints, dtype=np.bool_),
            clock=np.zeros(2, dtype=np.int64),
            rejected=np.zeros(n_joints, dtype=np.int64),
            q=np.full(n_joints, config.adaptive_q_start),
            nis=np.ones(n_joints),
            disagreed=np.zeros(n_joints, dtype=np.int64),
            bone_length=np.full(n_joints, np.nan),
            bone_mean=np.full(n_joints, np.nan),
            bone_spread=np.zeros(n_joints),
            bone_samples=np.zeros(n_joints, dtype=np.int64),
            mirrored=np.zeros(1, dtype=np.int64),
        )

    def covariances(self, constant_velocity: bool) -> np.ndarray:
        """(J, n, n) per-axis covariance of every joint, n = 2 (constant velocity) or 1."""
        if not constant_velocity:
            return self.pp[:, None, None].copy()
        rows = (np.stack([self.pp, self.pv], axis=1), np.stack([self.pv, self.vv], axis=1))
        return np.stack(rows, axis=1)


class Rig(NamedTuple):
    """The geometry swap correction and adaptive theta need, as the kernel reads it."""

    mirror: np.ndarray
    """(J,) int64: the joint each joint's label swaps with (itself if unpaired)."""
    torso: np.ndarray
    """(4,) int64: left shoulder, right shoulder, left hip, right hip."""
    sensor_positions: np.ndarray
    """(S, 3) float64, m."""
    sensor_axes: np.ndarray
    """(S, 3) float64, unit viewing directions."""
    parent: np.ndarray
    """(J,) int64: each joint's parent in the skeleton, -1 for a root or without bones."""
    order: np.ndarray
    """(J,) int64: the joints, every parent before its children (skeleton-aware coasting)."""
    feet: np.ndarray
    """(F, 2) int64: (ankle, foot) joint pairs, the label-free facing cue at a restart."""

    @classmethod
    def of(cls, geometry: SensorGeometry | None, n_sensors: int, n_joints: int) -> Rig:
        """The rig of ``geometry`` (checked against the method's sensors and joints); without
        one, no pairs and zero coordinates, which nothing reads (the switches are off)."""
        mirror = np.arange(n_joints, dtype=np.int64)
        parent = np.full(n_joints, -1, dtype=np.int64)
        if geometry is None:
            zeros = np.zeros((n_sensors, 3))
            order = np.arange(n_joints, dtype=np.int64)
            torso, feet = np.zeros(4, dtype=np.int64), np.zeros((0, 2), dtype=np.int64)
            return cls(mirror, torso, zeros, zeros.copy(), parent, order, feet)
        geometry.check(n_sensors, n_joints)
        left, right = geometry.left_right.T
        mirror[left], mirror[right] = right, left
        for a, b in geometry.bones.tolist():
            parent[b] = a
        return cls(
            mirror=mirror,
            torso=np.array(geometry.torso, dtype=np.int64),
            sensor_positions=np.array(geometry.sensor_positions, dtype=np.float64),
            sensor_axes=np.array(geometry.sensor_axes, dtype=np.float64),
            parent=parent,
            order=parents_first(parent),
            feet=np.array(geometry.feet, dtype=np.int64).reshape(-1, 2),
        )


def parents_first(parent: np.ndarray) -> np.ndarray:
    """The joint indices ordered by depth in the tree ``parent`` (-1 a root), so every parent
    comes before its children; `FusionError` on a cycle."""
    depth = np.zeros(parent.shape[0], dtype=np.int64)
    for j in range(parent.shape[0]):
        p, steps = int(parent[j]), 0
        while p >= 0:
            steps += 1
            if steps > parent.shape[0]:
                raise FusionError("geometry bones contain a cycle")
            p = int(parent[p])
        depth[j] = steps
    return np.argsort(depth, kind="stable").astype(np.int64)


class History(NamedTuple):
    """The forward posteriors of K frames that RTS smoothing needs, smoothed in place."""

    position: np.ndarray
    """(K, J, 3) float64."""
    velocity: np.ndarray
    """(K, J, 3) float64 (NaN with the position model)."""
    pp: np.ndarray
    """(K, J) float64 (NaN where the joint has no estimate yet)."""
    pv: np.ndarray
    """(K, J) float64."""
    vv: np.ndarray
    """(K, J) float64."""
    dt_s: np.ndarray
    """(K,) float64: the interval of the transition into each frame."""
    restarted: np.ndarray
    """(K, J) bool: the joint's chain starts afresh at this frame."""
    q: np.ndarray
    """(K, J) float64: the process noise of the transition out of each frame (the result's
    ``process_noise``: per joint with adaptive process noise)."""


class KernelParams(NamedTuple):
    """The constants the kernel reads, by name: `FusionConfig`'s in fixed types (bool, float,
    int), what is derived from them once, the switches as they act (swap correction and
    adaptive theta only with a rig), and what picks a baseline. Built by `kernel_params`.

    A NamedTuple of scalars, not a numpy record: numba keeps its fields in registers, while a
    record is a pointer that the compiler must assume the output arrays may alias."""

    constant_velocity: bool
    """``motion_model == "constant_velocity"``; else the position model."""
    q_accel: float
    q_position: float
    theta_f: float
    r0: float
    l_min: float
    likelihood_cap: float
    """-2 ln l_min: the largest d2 a swap score counts (the likelihood floor)."""
    discontinuity_gain: float
    consensus_scoring: bool
    inferred_gain: float
    initial_position_variance: float
    initial_velocity_variance: float
    reinit_after_ns: int
    """``reinit_after_s`` in whole ns."""
    nominal_dt_s: float
    swap_correction: bool
    """``swap_correction`` and the method has a rig."""
    adaptive_theta: bool
    """``adaptive_theta`` and the method has a rig."""
    restart_facing: bool
    facing_feet_min_m: float
    facing_recovery_frames: int
    depth_noise_a: float
    depth_noise_b: float
    adaptive_theta_k: float
    gate: float
    """The ``gated`` baseline's d2 threshold (NaN for the other methods)."""
    gated_reinit_frames: int
    confidence_weight_tracked: float
    confidence_weight_inferred: float
    adaptive_process_noise: bool
    """``adaptive_process_noise`` with the constant-velocity model, in the proposed method."""
    adaptive_q_min: float
    adaptive_q_max: float
    adaptive_q_smoothing: float
    adaptive_q_max_step: float
    adaptive_q_target_nis: float
    track_recovery: bool
    """``track_recovery``, in the proposed method."""
    recovery_d2: float
    recovery_agreement_m: float
    recovery_frames: int
    skeleton_coasting: bool
    """``skeleton_coasting``, in the proposed method."""
    coast_velocity_time_s: float
    coast_horizon_ns: int
    """``coast_horizon_s`` in whole ns."""
    bone_median_step_m: float
    bone_constraint: bool
    """``bone_constraint`` with skeleton-aware coasting, in the proposed method."""
    bone_constraint_weight: float
    bone_length_source: int
    """``bone_length_source``: 0 ``sensors``, 1 ``fused``, 2 ``fused_median``."""
    bone_length_min_gain: float
    """1 / ``bone_length_memory_frames``."""
    bone_length_clip_m: float
    bone_length_warmup_frames: int
    bone_projection: bool
    """``bone_projection`` with skeleton-aware coasting, in the proposed method."""
    bone_projection_feedback: bool
    bone_projection_sweeps: int
    reference: int
    """The sensor ``centre`` and ``centre_kf`` follow."""
    raw_weighting: int
    """Which raw baseline `fusion.kernel.raw_block` runs: 0 centre, 1 average, 2 confidence."""


def kernel_params(
    config: FusionConfig,
    *,
    geometry: bool = False,
    gate: float = math.nan,
    reference: int = 0,
    raw_weighting: int = 0,
    fusion_rules: bool = False,
) -> KernelParams:
    """The `KernelParams` of ``config``. ``geometry``: the method has a rig, so its swap
    correction and adaptive theta act as configured. ``fusion_rules``: the method is the
    proposed one, so adaptive process noise, track recovery and skeleton-aware coasting act as
    configured (the baselines never use them)."""
    return KernelParams(
        constant_velocity=config.motion_model == "constant_velocity",
        q_accel=float(config.q_accel),
        q_position=float(config.q_position),
        theta_f=float(config.theta_f),
        r0=float(config.r0),
        l_min=float(config.l_min),
        likelihood_cap=-2.0 * math.log(config.l_min),
        discontinuity_gain=float(config.discontinuity_gain),
        consensus_scoring=bool(config.consensus_scoring),
        inferred_gain=float(config.inferred_gain),
        initial_position_variance=float(config.initial_position_variance),
        initial_velocity_variance=float(config.initial_velocity_variance),
        reinit_after_ns=round(config.reinit_after_s * 1e9),
        nominal_dt_s=float(config.nominal_dt_s),
        swap_correction=geometry and config.swap_correction,
        adaptive_theta=geometry and config.adaptive_theta,
        restart_facing=geometry and config.restart_facing,
        facing_feet_min_m=float(config.facing_feet_min_m),
        facing_recovery_frames=int(config.facing_recovery_frames),
        depth_noise_a=float(config.depth_noise_a),
        depth_noise_b=float(config.depth_noise_b),
        adaptive_theta_k=float(config.adaptive_theta_k),
        gate=float(gate),
        gated_reinit_frames=int(config.gated_reinit_frames),
        confidence_weight_tracked=float(config.confidence_weight_tracked),
        confidence_weight_inferred=float(config.confidence_weight_inferred),
        adaptive_process_noise=fusion_rules
        and config.adaptive_process_noise
        and config.motion_model == "constant_velocity",
        adaptive_q_min=float(config.adaptive_q_min),
        adaptive_q_max=float(config.adaptive_q_max),
        adaptive_q_smoothing=float(config.adaptive_q_smoothing),
        adaptive_q_max_step=float(config.adaptive_q_max_step),
        adaptive_q_target_nis=float(config.adaptive_q_target_nis),
        track_recovery=fusion_rules and config.track_recovery,
        recovery_d2=float(config.recovery_d2),
        recovery_agreement_m=float(config.recovery_agreement_m),
        recovery_frames=int(config.recovery_frames),
        skeleton_coasting=fusion_rules and config.skeleton_coasting,
        coast_velocity_time_s=float(config.coast_velocity_time_s),
        coast_horizon_ns=round(config.coast_horizon_s * 1e9),
        bone_median_step_m=float(config.bone_median_step_m),
        bone_constraint=fusion_rules and config.skeleton_coasting and config.bone_constraint,
        bone_constraint_weight=float(config.bone_constraint_weight),
        bone_length_source=BONE_LENGTH_SOURCES.index(config.bone_length_source),
        bone_length_min_gain=1.0 / config.bone_length_memory_frames,
        bone_length_clip_m=float(config.bone_length_clip_m),
        bone_length_warmup_frames=int(config.bone_length_warmup_frames),
        bone_projection=fusion_rules and config.skeleton_coasting and config.bone_projection,
        bone_projection_feedback=bool(config.bone_projection_feedback),
        bone_projection_sweeps=int(config.bone_projection_sweeps),
        reference=int(reference),
        raw_weighting=int(raw_weighting),
    )
