"""Shared builders for the fusion tests: frame groups by hand, and random structured scenes.

A plain module with a name unique in the test tree (pytest puts this folder on sys.path)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from fusion import FrameGroup, SensorGeometry, TrackingState

FRAME_NS = 33_333_333


def make_group(
    t_ns: int,
    positions: np.ndarray,
    tracking_state: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> FrameGroup:
    """A group from (S, J, 3) positions; by default every finite entry is valid and tracked."""
    positions = np.asarray(positions, dtype=np.float64)
    if valid is None:
        valid = np.isfinite(positions).all(axis=2)
    if tracking_state is None:
        tracking_state = np.full(valid.shape, TrackingState.TRACKED, dtype=np.uint8)
    return FrameGroup(t_ns, positions, np.asarray(tracking_state, np.uint8), np.asarray(valid))


class Scene:
    """A random but structured recording of ``n_joints`` joints by ``n_sensors`` sensors.

    Joints rest, walk (0.5 m/s) and dash (3 m/s) in random segments; sensors add 1-2 cm noise,
    now and then a 0.3-0.6 m outlier; entries drop out (NaN, invalid), are inferred, or are
    valid but NOT_TRACKED; the last sensor dies half-way; joint 0 is hidden from every sensor for
    0.7 s (longer than reinit_after_s); timestamps jitter, skip frames and once repeat.
    """

    def __init__(self, seed: int, n_sensors: int, n_joints: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.n_sensors, self.n_joints = n_sensors, n_joints
        self.truth = self.rng.uniform([-1.0, 0.0, 2.0], [1.0, 2.0, 4.0], size=(n_joints, 3))
        self.velocity = np.zeros((n_joints, 3))

    def _move(self, dt: float) -> None:
        rng = self.rng
        switch = rng.random(self.n_joints) < 0.1
        speeds = rng.choice([0.0, 0.5, 3.0], size=self.n_joints, p=[0.4, 0.4, 0.2])
        directions = rng.normal(size=(self.n_joints, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        self.velocity[switch] = (speeds[:, None] * directions)[switch]
        self.truth = self.truth + self.velocity * dt

    def _observe(self, frame: int, n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng, shape = self.rng, (self.n_sensors, self.n_joints)
        positions = self.truth + rng.normal(scale=rng.uniform(0.01, 0.02), size=(*shape, 3))
        outliers = rng.random(shape) < 0.03
        jumps = rng.normal(size=(*shape, 3))
        jumps *= rng.uniform(0.3, 0.6, size=(*shape, 1)) / np.linalg.norm(jumps, axis=2)[..., None]
        positions[outliers] += jumps[outliers]
        valid = rng.random(shape) > 0.1
        if frame > n_frames // 2:
            valid[-1] = False
        if 10 <= frame < 31:
            valid[:, 0] = False
        states = rng.choice([0, 1, 2], size=shape, p=[0.05, 0.2, 0.75]).astype(np.uint8)
        positions[~valid] = np.nan
        return positions, states, valid

    def frames(self, n_frames: int) -> Iterator[FrameGroup]:
        """``n_frames`` frame groups, lazily, so a test can adjust each against its filter."""
        t_ns = 0
        for frame in range(n_frames):
            step = int(FRAME_NS * self.rng.choice([1, 1, 1, 1, 1, 1, 2, 3]))
            step += int(self.rng.integers(-2_000_000, 2_000_000))
            if frame == n_frames // 3:
                step = 0
            t_ns += step if frame else 0
            self._move(max(step, 0) * 1e-9)
            yield FrameGroup(t_ns, *self._observe(frame, n_frames))


def nudge_off_threshold(
    group: FrameGroup, previous: np.ndarray, theta: float, margin: float = 1e-6
) -> None:
    """Move, in place, every observation whose distance from ``previous`` (J, 3) lies within
    ``margin`` of ``theta`` radially out to ``theta + 10 margin``, so that rounding cannot flip
    a motion vote between two implementations."""
    offset = group.positions - previous
    distance = np.linalg.norm(offset, axis=2)
    close = np.abs(distance - theta) < margin
    if close.any():
        scale = (theta + 10 * margin) / distance[close]
        group.positions[close] = previous[np.nonzero(close)[1]] + offset[close] * scale[:, None]


BODY = np.array(
    [  # a 15-joint body in its own frame, m: x to its left, y up, z forward (right-handed)
        [0.0, 0.0, 0.0],  # 0 spine base
        [0.0, 0.5, 0.0],  # 1 neck
        [0.0, 0.7, 0.02],  # 2 head
        [0.18, 0.5, 0.0],  # 3 left shoulder
        [-0.18, 0.5, 0.0],  # 4 right shoulder
        [0.25, 0.25, 0.0],  # 5 left elbow
        [-0.25, 0.25, 0.0],  # 6 right elbow
        [0.28, 0.02, 0.05],  # 7 left wrist
        [-0.28, 0.02, 0.05],  # 8 right wrist
        [0.1, -0.02, 0.0],  # 9 left hip
        [-0.1, -0.02, 0.0],  # 10 right hip
        [0.11, -0.45, 0.02],  # 11 left knee
        [-0.11, -0.45, 0.02],  # 12 right knee
        [0.11, -0.85, 0.0],  # 13 left ankle
        [-0.11, -0.85, 0.0],  # 14 right ankle
    ]
)
LEFT_RIGHT = np.array([[3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14]])
TORSO = np.array([3, 4, 9, 10])
MIRROR = np.array([0, 1, 2, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13])
"""The label each joint gets in a view from behind."""
CENTRE = np.array([0.0, 0.0, 3.0])
BONES = np.array(
    [[0, 1], [1, 2], [1, 3], [1, 4], [3, 5], [4, 6], [5, 7], [6, 8], [0, 9], [0, 10],
     [9, 11], [10, 12], [11, 13], [12, 14]]
)  # fmt: skip
"""(parent, child) of `BODY`'s bones."""


def arc_rig(
    n_sensors: int = 5, radius: float = 3.0, bones: np.ndarray | None = None
) -> SensorGeometry:
    """Sensors spread evenly on a half circle of ``radius`` around `CENTRE`, each facing it,
    the middle one at the origin looking along +z (the paper's rig: 5 sensors over 180 deg)."""
    angles = np.radians(np.linspace(-90.0, 90.0, n_sensors))
    outward = np.stack([np.sin(angles), np.zeros(n_sensors), -np.cos(angles)], axis=1)
    if bones is None:
        return SensorGeometry(LEFT_RIGHT, TORSO, CENTRE + radius * outward, -outward)
    return SensorGeometry(LEFT_RIGHT, TORSO, CENTRE + radius * outward, -outward, bones)


def pose(yaw: float, limbs: np.ndarray = BODY, at: np.ndarray = CENTRE) -> np.ndarray:
    """(J, 3) world positions of the body ``limbs`` (in its own frame) turned by ``yaw`` about
    the vertical (0: facing +z) and standing at ``at``."""
    left = np.array([np.cos(yaw), 0.0, -np.sin(yaw)])
    forward = np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    return (
        at
        + limbs[:, :1] * left
        + limbs[:, 1:2] * np.array([0.0, 1.0, 0.0])
        + limbs[:, 2:] * forward
    )


def behind(yaw: float, geometry: SensorGeometry, at: np.ndarray = CENTRE) -> np.ndarray:
    """(S,) bool: the sensors behind a body at ``at`` facing ``yaw``."""
    forward = np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    return (geometry.sensor_positions - at) @ forward < 0


def kinect_views(truth: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """(S, J, 3) what each sensor reports of ``truth`` (J, 3), noise-free: the ``mirrored``
    (S,) sensors, which see the back, with the left and right labels exchanged."""
    return np.where(mirrored[:, None, None], truth[MIRROR], truth)


class RigScene:
    """A random recording of `BODY` seen by `arc_rig` sensors that mirror it from behind.

    The body turns (up to 90 deg/s, changing now and then), its limbs swing (up to 15 cm at
    1.2 Hz, so fast joints occur); sensors add 1 cm noise plus depth noise growing with distance,
    now and then a 0.4 m outlier; entries drop out, are inferred or NOT_TRACKED, and now and then
    a sensor sees none of the paired joints (so only the facing can decide its labelling);
    timestamps skip frames and jitter. With ``hide_limbs``, the rig knows `BONES` and the left
    wrists drop out of every sensor now and then (frames 20-29 and 50-69), so
    skeleton-aware coasting has work within and past its horizon."""

    def __init__(self, seed: int, n_sensors: int = 5, hide_limbs: bool = False) -> None:
        self.rng = np.random.default_rng(seed)
        self.hide_limbs = hide_limbs
        self.geometry = arc_rig(n_sensors, bones=BONES if hide_limbs else None)
        self.phase = self.rng.uniform(0, 2 * np.pi, size=(len(BODY), 1))
        self.swing = self.rng.uniform(0.0, 0.15, size=(len(BODY), 3))
        self.yaw = self.rng.uniform(-np.pi, np.pi)

    def frames(self, n_frames: int) -> Iterator[FrameGroup]:
        rng, geometry, t_ns, turn = self.rng, self.geometry, 0, 0.0
        shape = (len(geometry.sensor_positions), len(BODY))
        for frame in range(n_frames):
            step = int(FRAME_NS * rng.choice([1, 1, 1, 1, 2])) + int(rng.integers(-1e6, 1e6))
            t_ns += step if frame else 0
            if rng.random() < 0.05:
                turn = rng.uniform(-np.pi / 2, np.pi / 2)
            self.yaw += turn * step * 1e-9
            limbs = BODY + self.swing * np.sin(2 * np.pi * 1.2 * t_ns * 1e-9 + self.phase)
            truth = pose(self.yaw, limbs)
            positions = kinect_views(truth, behind(self.yaw, geometry))
            depth = np.vecdot(
                positions - geometry.sensor_positions[:, None], geometry.sensor_axes[:, None]
            )
            along = rng.normal(size=shape) * (0.005 + 0.001 * depth**2)
            positions += rng.normal(scale=0.01, size=(*shape, 3))
            positions += along[..., None] * geometry.sensor_axes[:, None]
            positions[rng.random(shape) < 0.02] += 0.4
            valid = rng.random(shape) > 0.1
            valid[np.ix_(rng.random(shape[0]) < 0.05, LEFT_RIGHT.ravel())] = False
            if self.hide_limbs and (20 <= frame < 30 or 50 <= frame < 70):
                valid[:, [7, 8]] = False
            positions[~valid] = np.nan
            states = rng.choice([0, 1, 2], size=shape, p=[0.03, 0.2, 0.77]).astype(np.uint8)
            yield FrameGroup(t_ns, positions, states, valid)
