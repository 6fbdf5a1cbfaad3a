"""The frame an export writes in: the lab frame on the floor, or the reference camera's.

Sessions live in the reference camera's frame (its axes say nothing about gravity: an Azure
Kinect's y points down). Tools outside kinlog expect a lab frame: OpenSim and BVH y up, C3D
and Foxglove z up, origin on the floor. :func:`output_frame` gives the 4x4 from the session's
global frame into the frame an export asked for, with the name it is written under:

- ``lab``: the floor kinlog estimates from the skeletons (``Session.floor()``, see
  ``kinlog.session.floor``): ``lab_y_up`` or ``lab_z_up``, origin on the floor under where
  the subject stood. In a session whose Kinects are not calibrated (no ``to_global`` set)
  their frames do not agree, so the floor comes from the reference Kinect alone (whose frame
  is the global one). Where no floor can be estimated (no frames with head and both feet
  tracked), the reference camera's frame turned so that its convention's up axis is up
  (``camera_y_up`` / ``camera_z_up``, origin at the camera), and a note says so.
- ``camera``: the session's global frame as it is (the reference sensor's axes, named by its
  coordinate convention, e.g. ``azure_depth_camera``): what the exports wrote before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from converters.kinlog_mcap import z_up as z_up_rotation
from converters.schema import TRACKED
from kinlog.errors import KinlogError
from kinlog.session.directory import Session
from kinlog.session.floor import Floor, floor_from_points

FRAMES = ("lab", "camera")

# z-up (x forward, y left, z up) -> y-up (x left, y up, z forward): a right-handed relabelling.
REFERENCE_FLOOR_ROWS = 20_000
"""Rows of the reference Kinect sampled (evenly) for its floor, as ``Session.floor`` does."""
_Z_UP_TO_Y_UP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class OutputFrame:
    """Where an export's points are: ``transform`` (4x4) maps the session's global frame
    into it; ``name`` labels it in the files; ``on_floor`` says whether the origin is on the
    estimated floor; ``note`` says in words what it is."""

    transform: np.ndarray
    name: str
    on_floor: bool
    note: str

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``points`` (..., 3) in the global frame, in this frame (NaN stays NaN)."""
        return points @ self.transform[:3, :3].T + self.transform[:3, 3]

    def to_dict(self) -> dict[str, object]:
        """What an export's JSON report says about its frame."""
        return {"coordinates": self.name, "on_floor": self.on_floor, "frame_note": self.note,
                "to_frame": self.transform.tolist()}  # fmt: skip


def reference_floor(session: Session) -> Floor | None:
    """The floor under the reference Kinect's skeletons alone (evenly sampled rows, as
    ``Session.floor`` samples every sensor): for sessions whose sensors are not calibrated."""
    view = session.sensors()[session.reference_index]
    n = view.table.num_rows
    rows = np.unique(np.linspace(0, n - 1, min(n, REFERENCE_FLOOR_ROWS)).astype(np.int64))
    points, states = view.gather(rows)
    return floor_from_points(points, states == TRACKED, session.skeleton)


def output_frame(session: Session, frame: str = "lab", z_up: bool = False) -> OutputFrame:
    """The frame ``frame`` (``lab`` or ``camera``) of ``session``, y up or (``z_up``) z up."""
    if frame not in FRAMES:
        raise KinlogError(f"unknown frame {frame!r}; give one of {', '.join(FRAMES)}")
    camera = session.source(session.manifest.reference)[0].coordinates
    if frame == "camera":
        return OutputFrame(np.eye(4), camera, False,
                           f"camera frame: the reference sensor's axes ({camera})")  # fmt: skip
    axis = "z" if z_up else "y"
    floor = session.floor() if session.calibrated else reference_floor(session)
    if floor is not None:
        whose = "skeletons" if session.calibrated else "reference Kinect (not calibrated)"
        return OutputFrame(floor.to_lab(z_up), f"lab_{axis}_up", True,
                           f"lab frame: {axis} up, origin on the floor estimated from the "
                           f"{whose}")  # fmt: skip
    rotation = z_up_rotation(camera)
    if not z_up:
        rotation = _Z_UP_TO_Y_UP @ rotation
    transform = np.eye(4)
    transform[:3, :3] = rotation
    return OutputFrame(transform, f"camera_{axis}_up", False,
                       f"no floor found (no frames with head and both feet tracked): the "
                       f"reference camera's frame ({camera}) turned {axis} up, origin at the "
                       "camera")  # fmt: skip
