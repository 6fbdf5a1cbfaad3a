"""The floor plane and the up direction of a session's global frame, from the data.

The global frame is the reference Kinect's camera frame, which is tilted (a Kinect on a
tripod looks down at the subject), so "up" is not an axis of it. Recording (a grid under
the feet) and lab-frame exports need the floor:

- **up**: from the mocap's frame when the session has a mocap source with a world
  convention (``motive_y_up``, ``bvh_y_up``, ``ros_z_up``, ``lab_z_up``: gravity-aligned by
  definition) and a transform that is not a placeholder; otherwise gravity from standing
  poses: the median direction from the pelvis to the neck over the session's frames (a
  person stands upright most of the time; a kick or a bow moves the median by little);
- **grounds**: at least ``MIN_FRAMES`` sampled frames must show a left and a right foot (or
  ankle) tracked at once, or there is no floor (a take framed above the knees has none);
- **height**: the floor lies at the 2nd percentile of the tracked foot joints' height
  along up, over every calibrated Kinect (Kinect feet are a few cm above the sole, so the
  plane is at the foot joints, not at the soles);
- **origin**: the median foot position, projected onto that plane.

`floor_from_points` estimates the same floor from one stream's positions alone (the body axis
from the feet's midpoint to the head, averaged; the floor at the low percentile of the feet),
for a sensor whose frame is not the session's (an uncalibrated reference's exports).

Stored in the manifest as ``[floor] up = [x, y, z]``, ``origin = [x, y, z]``, ``height``
(``up . p = height`` on the floor) and ``source`` (``mocap`` or ``standing poses``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from converters.schema import COORDINATES, TRACKED
from converters.skeletons import SkeletonModel
from kinlog.errors import KinlogError

if TYPE_CHECKING:
    from kinlog.session.directory import SensorView, Session
    from kinlog.session.sync import SyncPlan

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


def estimate_floor(session: Session, plan: SyncPlan | None = None) -> Floor | None:
    """The floor of ``session`` from its data (module docstring); None without any tracked
    foot (or, without mocap, any tracked spine). ``plan`` is the session's plan of its main
    subject (``session.plan()``) when the caller has it already: computed otherwise."""
    plan = plan if plan is not None else session.plan()
    skeleton = session.skeleton
    state = session.calibration_state()
    names = list(skeleton.joints)
    feet = [names.index(j) for j in FOOT_JOINTS if j in names]
    base, neck = skeleton.torso[2:4], (skeleton.torso[0], skeleton.torso[1])  # hips, shoulders
    pick = np.linspace(0, plan.grid.frames - 1, min(plan.grid.frames, SAMPLE_FRAMES))
    pick = np.unique(pick.astype(int)) if plan.grid.frames else np.zeros(0, int)
    spines, foot_points = [], []
    stood = 0  # sampled frames showing a left and a right foot (or ankle) tracked
    for s, view in enumerate(session.sensors()):
        if state[view.spec.name] == "uncalibrated":
            continue
        positions, tracking = _sampled(session, view, plan.rows[s, pick])
        ok = tracking == TRACKED
        hips = positions[:, list(base)].mean(axis=1)
        shoulders = positions[:, list(neck)].mean(axis=1)
        good = ok[:, list(base)].all(1) & ok[:, list(neck)].all(1)
        spines.append((shoulders - hips)[good])
        left = [names.index(j) for j in names if j in FOOT_JOINTS and "LEFT" in j.upper()]
        right = [names.index(j) for j in names if j in FOOT_JOINTS and "RIGHT" in j.upper()]
        standing = ok[:, left].any(axis=1) & ok[:, right].any(axis=1)
        stood += int(standing.sum())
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
    if not len(points) or stood < MIN_FRAMES:  # feet never both seen: no grounds for a floor
        return None
    heights = points @ up
    floor = float(np.percentile(heights, FLOOR_PERCENTILE))
    centre = np.median(points, axis=0)
    origin = centre - (centre @ up - floor) * up
    return Floor(up, origin, source)


def _sampled(session: Session, view: SensorView, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`SensorView.gather` of ``rows`` (-1: none), `SAMPLE_PIECE` rows at a time with the
    source's pages handed back after each piece: an even sample of a long session touches
    nearly every page of the columns it reads, and gathered at once it held them all (74 MB
    of page cache at 60 minutes, on top of whatever the process held already)."""
    positions = np.empty((len(rows), len(view.joints), 3))
    tracking = np.empty((len(rows), len(view.joints)), dtype=np.uint8)
    for start in range(0, len(rows), SAMPLE_PIECE):
        piece = slice(start, start + SAMPLE_PIECE)
        view.gather(rows[piece], positions=positions[piece], tracking=tracking[piece])
        session.release_pages()
    return positions, tracking


SAMPLE_PIECE = 500
"""Sampled rows gathered between two hand-backs of the pages (`_sampled`)."""
MIN_FRAMES = 10
"""Frames with head and both feet needed for `floor_from_points`."""
FOOT_PAIRS = {
    "kinect_v2": ("FootLeft", "FootRight", "AnkleLeft", "AnkleRight"),
    "azure_kinect": ("FOOT_LEFT", "FOOT_RIGHT", "ANKLE_LEFT", "ANKLE_RIGHT"),
}
HEAD_JOINTS = {"kinect_v2": "Head", "azure_kinect": "HEAD"}
BASE_JOINTS = {"kinect_v2": "SpineBase", "azure_kinect": "PELVIS"}


def floor_from_points(
    positions: np.ndarray, tracked: np.ndarray, skeleton: SkeletonModel
) -> Floor | None:
    """The floor under a skeleton stream: ``positions`` (n, J, 3) in the global frame,
    ``tracked`` (n, J) bool; None without ``MIN_FRAMES`` frames showing head and feet, or for
    a skeleton without feet (mocap marker sets)."""
    if skeleton.name not in FOOT_PAIRS:
        return None
    feet = [skeleton.index(j) for j in FOOT_PAIRS[skeleton.name]]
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
    return Floor(up, origin, "standing poses")
