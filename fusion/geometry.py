"""Where the sensors stand and which joints mirror which: what swap correction and the adaptive
vote threshold need beyond the frames (METHOD.md "Left/right swaps and the vote threshold")."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fusion.errors import FusionError


def _frozen(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@dataclass(frozen=True, slots=True)
class SensorGeometry:
    """The rig and the body model as index and coordinate arrays (``fusion`` takes no skeleton
    objects, DESIGN.md). Coordinates are in the global frame, which must be right-handed (DESIGN.md:
    every frame is), since the torso's facing is a cross product.

    Construction copies the arrays (read-only), normalises the axes and checks what it can on its
    own; `check` checks the indices against a method's sensors and joints.
    """

    left_right: np.ndarray
    """(P, 2) int: joint index pairs (left, right), each joint in at most one pair. The shoulders
    and hips should be among them: a mirrored sensor mislabels its torso too."""
    torso: np.ndarray
    """(4,) int: left shoulder, right shoulder, left hip, right hip, which give the torso's
    facing."""
    sensor_positions: np.ndarray
    """(S, 3) float: each sensor's position in the global frame, m."""
    sensor_axes: np.ndarray
    """(S, 3) float: each sensor's viewing direction in the global frame (its optical axis, the
    direction of increasing depth), stored normalised."""
    bones: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int64))
    """(B, 2) int: the skeleton's bones as (parent, child) joint indices, each joint the child
    of at most one bone; what skeleton-aware coasting keeps a predicted joint to. Empty (the
    default): no coasting to the body."""

    feet: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int64))
    """(F, 2) int: (ankle, foot) joint index pairs: which way the feet point from the ankles
    is the facing cue that no left/right mislabelling flips (swap correction at a restart).
    Empty (the default): the sensors' torso normals decide alone."""

    def __post_init__(self) -> None:
        bones = np.array(self.bones, dtype=np.int64).reshape(-1, 2)
        feet = np.array(self.feet, dtype=np.int64).reshape(-1, 2)
        if len(set(bones[:, 1].tolist())) != len(bones):
            raise FusionError("geometry bones must give each joint at most one parent")
        pairs = np.array(self.left_right, dtype=np.int64).reshape(-1, 2)
        torso = np.array(self.torso, dtype=np.int64)
        positions = np.array(self.sensor_positions, dtype=np.float64)
        axes = np.array(self.sensor_axes, dtype=np.float64)
        if torso.shape != (4,) or len(set(torso.tolist())) != 4:
            raise FusionError(f"geometry torso must be 4 distinct joint indices, not {torso}")
        if len(set(pairs.ravel().tolist())) != pairs.size:
            raise FusionError("geometry left_right pairs must not share a joint")
        if positions.ndim != 2 or positions.shape[1] != 3 or axes.shape != positions.shape:
            raise FusionError(
                f"geometry sensor_positions {positions.shape} and sensor_axes {axes.shape} "
                "must both be (S, 3)"
            )
        length = np.linalg.norm(axes, axis=1, keepdims=True)
        if not (np.isfinite(positions).all() and np.isfinite(length).all() and (length > 0).all()):
            raise FusionError("geometry sensor positions and axes must be finite, axes non-zero")
        for name, value in (
            ("left_right", pairs),
            ("torso", torso),
            ("sensor_positions", positions),
            ("sensor_axes", axes / length),
            ("bones", bones),
            ("feet", feet),
        ):
            object.__setattr__(self, name, _frozen(value))

    def check(self, n_sensors: int, n_joints: int) -> None:
        """Raise `FusionError` unless this geometry fits ``n_sensors`` sensors, ``n_joints``
        joints."""
        if len(self.sensor_positions) != n_sensors:
            raise FusionError(
                f"geometry has {len(self.sensor_positions)} sensors, the method {n_sensors}"
            )
        named = (
            ("left_right", self.left_right),
            ("torso", self.torso),
            ("bones", self.bones),
            ("feet", self.feet),
        )
        for name, indices in named:
            if indices.size and not (indices.min() >= 0 and indices.max() < n_joints):
                raise FusionError(f"geometry {name} indices must be in 0..{n_joints - 1}")
