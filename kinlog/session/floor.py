"""The floor plane and the up direction of a session's global frame, from the data.

The global frame is the reference Kinect's camera frame, which is tilted (a Kinect on a
tripod looks down at the subject), so "up" is not an axis of it. Recording (a grid under
the feet) and lab-frame exports need the floor:

- **up**: from the mocap's frame when the session has a mocap source with a world
  convention (``motive_y_up``, ``bvh_y_up``, ``ros_z_up``, ``lab_z_up``: gravity-aligned by
  definition) and a transform that is not a placeholder; otherwise gravity from standing
  poses: the median direction from the pelvis to the neck over the session's frames (a
  person stands upright most of the time; a kick or a bow moves the median by little);
- **height**: the floor lies at the 2nd percentile of the tracked foot joints' height
  along up, over every calibrated Kinect (Kinect feet are a few cm above the sole, so the
  plane is at the foot joints, not at the soles);
- **origin**: the median foot position, projected onto that plane.

Stored in the manifest as ``[floor] up = [x, y, z]``, ``origin = [x, y, z]``, ``height``
(``up . p = height`` on the floor) and ``source`` (``mocap`` or ``standing poses``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from converters.schema import COORDINATES, TRACKED
from kinlog.errors import KinlogError

if TYPE_CHECKING:
    from kinlog.session.directory import Session

WORLD_CONVENTIONS = ("motive_y_up", "bvh_y_up", "ros_z_up", "lab_z_up")
FOOT_JOINTS = ("FootLeft", "FootRight", "AnkleLeft", "AnkleRight", "FOOT_LEFT", "FOOT_RIGHT",
               "ANKLE_LEFT", "ANKLE_RIGHT")  # fmt: skip
SAMPLE_FRAMES = 5000  # grid frames sampled, evenly over the session: bounded cost
FLOOR_PERCENTILE = 2.0


@dataclass(frozen=True)
class Floor:
    """The floor plane in the global frame: ``up . p == height`` for points ``p`` on it."""

    up: np.ndarray
    """(3,) unit vector against gravity, global frame."""
    origin: np.ndarray
    """(3,) a point on the floor under the subject (median foot position, projected)."""
    source: str = ""
    """Where up came from: ``mocap`` or ``standing poses``."""

    @property
    def height(self) -> float:
        """The plane's offset along ``up`` (``up . origin``)."""
        return float(self.up @ self.origin)

    def height_of(self, points: np.ndarray) -> np.ndarray:
        """Height of points (..., 3) above the floor, metres."""
        return points @ self.up - self.height

    def to_toml(self) -> dict[str, Any]:
        """The manifest's ``[floor]`` table."""
        return {"up": [round(float(v), 6) for v in self.up],
                "origin": [round(float(v), 5) for v in self.origin],
                "height": round(self.height, 5), "source": self.source}  # fmt: skip

    @classmethod
    def from_toml(cls, doc: dict[str, Any]) -> Floor:
        """From the manifest's ``[floor]`` table (``up`` and ``origin``)."""
        up = np.asarray(doc["up"], dtype=float)
        return cls(up / np.linalg.norm(up), np.asarray(doc["origin"], dtype=float),
                   str(doc.get("source", "")))  # fmt: skip


def _mocap_up(session: Session) -> np.ndarray | None:
    """Up from a mocap source in a gravity-aligned world frame with a real transform."""
    for spec in session.manifest.mocap:
        try:
            meta = session.source(spec.name)[0]
        except KinlogError:  # an unreadable mocap just gives no up
            continue
        if meta.coordinates not in WORLD_CONVENTIONS or spec.origin == "identity":
            continue
        convention = COORDINATES[meta.coordinates]
        axis = np.array([a == "up" for a in (convention.x, convention.y, convention.z)], float)
        up = spec.to_global[:3, :3] @ axis
        return up / np.linalg.norm(up)
    return None


def estimate_floor(session: Session) -> Floor | None:
    """The floor of ``session`` from its data (module docstring); None without any tracked
    foot (or, without mocap, any tracked spine)."""
    plan = session.plan()
    skeleton = session.skeleton
    state = session.calibration_state()
    names = list(skeleton.joints)
    feet = [names.index(j) for j in FOOT_JOINTS if j in names]
    base, neck = skeleton.torso[2:4], (skeleton.torso[0], skeleton.torso[1])  # hips, shoulders
    pick = np.linspace(0, plan.grid.frames - 1, min(plan.grid.frames, SAMPLE_FRAMES))
    pick = np.unique(pick.astype(int)) if plan.grid.frames else np.zeros(0, int)
    spines, foot_points = [], []
    for s, view in enumerate(session.sensors()):
        if state[view.spec.name] == "uncalibrated":
            continue
        positions, tracking = view.gather(plan.rows[s, pick])
        ok = tracking == TRACKED
        hips = positions[:, list(base)].mean(axis=1)
        shoulders = positions[:, list(neck)].mean(axis=1)
        good = ok[:, list(base)].all(1) & ok[:, list(neck)].all(1)
        spines.append((shoulders - hips)[good])
        foot = positions[:, feet][ok[:, feet]]
        foot_points.append(foot)
    points = np.concatenate(foot_points) if foot_points else np.zeros((0, 3))
    up = _mocap_up(session)
    source = "mocap"
    if up is None:
        spine = np.concatenate(spines) if spines else np.zeros((0, 3))
        if not len(spine):
            return None
        unit = spine / np.linalg.norm(spine, axis=1, keepdims=True)
        up = np.median(unit, axis=0)
        up /= np.linalg.norm(up)
        source = "standing poses"
    if not len(points):
        return None
    heights = points @ up
    floor = float(np.percentile(heights, FLOOR_PERCENTILE))
    centre = np.median(points, axis=0)
    origin = centre - (centre @ up - floor) * up
    return Floor(up, origin, source)
