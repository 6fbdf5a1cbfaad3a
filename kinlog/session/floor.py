"""The floor and the up direction of a session, from the skeletons themselves.

Sessions live in the reference camera's frame, whose axes say nothing about gravity (an
Azure Kinect's y points down, a tilted Kinect v2's y is not vertical). The recording's floor
grid and the lab-frame exports need the real floor, so it is estimated from the data:

- **up**: the mean over tracked frames of the unit vector from the feet's midpoint to the
  head (a standing or walking person's body axis is vertical on average; lying poses are
  rare in capture sessions and only tilt the estimate, never flip it);
- **floor height**: along ``up``, a low percentile (``FLOOR_PERCENTILE``) of the foot joints'
  heights: the soles touch the floor at some point in nearly every take, and a low
  percentile rather than the minimum ignores the odd wild foot sample;
- **origin**: the median of the torso's base (the first torso joint's parent, SpineBase)
  projected onto that plane, so the lab frame is centred where the person stood.

The estimate needs ``MIN_FRAMES`` frames with head and both feet tracked; without them
`estimate_floor` returns None and callers fall back to the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from converters.skeletons import SkeletonModel

FLOOR_PERCENTILE = 2.0
"""Percentile of foot heights taken as the floor, %."""
MIN_FRAMES = 10
"""Frames with head and both feet needed for an estimate."""
FOOT_JOINTS = {
    "kinect_v2": ("FootLeft", "FootRight", "AnkleLeft", "AnkleRight"),
    "azure_kinect": ("FOOT_LEFT", "FOOT_RIGHT", "ANKLE_LEFT", "ANKLE_RIGHT"),
}
HEAD_JOINTS = {"kinect_v2": "Head", "azure_kinect": "HEAD"}
BASE_JOINTS = {"kinect_v2": "SpineBase", "azure_kinect": "PELVIS"}


@dataclass(frozen=True)
class Floor:
    """The floor plane and up direction in the session's global frame.

    ``up`` is a unit vector; ``origin`` a point on the floor (under where the subject
    stood). `to_lab` maps global coordinates into a right-handed lab frame whose y axis is
    ``up`` (y-up, OpenSim's convention) or, with ``z_up``, whose z axis is (C3D's)."""

    up: np.ndarray
    origin: np.ndarray

    def height(self, points: np.ndarray) -> np.ndarray:
        """Height of ``points`` (..., 3) above the floor, m."""
        return (np.asarray(points) - self.origin) @ self.up

    def to_lab(self, z_up: bool = False) -> np.ndarray:
        """4x4 rigid transform from the global frame into the lab frame on the floor."""
        up = self.up / np.linalg.norm(self.up)
        # a horizontal forward axis: the global z (a camera's optical axis) made horizontal,
        # or the global x where z is nearly vertical
        for seed in (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])):
            forward = seed - (seed @ up) * up
            if np.linalg.norm(forward) > 0.1:
                break
        forward /= np.linalg.norm(forward)
        side = np.cross(up, forward)  # x = y cross z for a right-handed (x, y=up, z=forward)
        rows = np.stack([side, up, forward]) if not z_up else np.stack([side, forward, up])
        if z_up:  # x, y horizontal, z up: x = y cross z must hold, so flip x
            rows[0] = np.cross(rows[1], rows[2])
        transform = np.eye(4)
        transform[:3, :3] = rows
        transform[:3, 3] = -rows @ self.origin
        return transform

    def to_dict(self) -> dict[str, list[float]]:
        """The floor as plain lists (JSON, TOML)."""
        return {"up": [float(v) for v in self.up], "origin": [float(v) for v in self.origin]}


def estimate_floor(
    positions: np.ndarray, tracked: np.ndarray, skeleton: SkeletonModel
) -> Floor | None:
    """The floor under a skeleton stream: ``positions`` (n, J, 3) in the global frame,
    ``tracked`` (n, J) bool; None without ``MIN_FRAMES`` frames showing head and feet, or for
    a skeleton without feet (mocap marker sets)."""
    if skeleton.name not in FOOT_JOINTS:
        return None
    feet = [skeleton.index(j) for j in FOOT_JOINTS[skeleton.name]]
    head = skeleton.index(HEAD_JOINTS[skeleton.name])
    base = skeleton.index(BASE_JOINTS[skeleton.name])
    both_feet = tracked[:, feet[0]] & tracked[:, feet[1]]
    usable = both_feet & tracked[:, head]
    if usable.sum() < MIN_FRAMES:
        return None
    axis = positions[usable, head] - positions[usable][:, feet[:2]].mean(axis=1)
    lengths = np.linalg.norm(axis, axis=1)
    axis = axis[lengths > 0.5]  # a body axis shorter than 50 cm is a crouch or a bad frame
    if len(axis) < MIN_FRAMES:
        return None
    up = (axis / np.linalg.norm(axis, axis=1, keepdims=True)).mean(axis=0)
    up /= np.linalg.norm(up)
    foot_points = positions[:, feet][tracked[:, feet]]
    floor_height = np.percentile(foot_points @ up, FLOOR_PERCENTILE)
    centre = np.median(positions[tracked[:, base], base], axis=0)
    origin = centre - (centre @ up - floor_height) * up
    return Floor(up, origin)
