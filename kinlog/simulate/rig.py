"""The simulated rig: N Kinects on an arc around the subject, the centre one the reference."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinlog.errors import KinlogError


@dataclass(frozen=True)
class Rig:
    """N Kinects evenly on an arc of ``arc_deg`` around the origin, ``radius_m`` out and
    ``height_m`` up, aiming at the subject's centre (``aim_height_m`` above the floor).
    Sensor i stands at angle -arc/2 + i arc/(N-1) from +z (the subject's starting facing),
    counter-clockwise seen from above; the reference is the centre one, index N // 2."""

    sensors: int = 5
    arc_deg: float = 180.0
    radius_m: float = 3.0
    height_m: float = 1.3
    aim_height_m: float = 1.0

    def __post_init__(self) -> None:
        if self.sensors < 1 or self.radius_m <= 0 or not 0 <= self.arc_deg <= 360:
            raise KinlogError("a rig needs at least one sensor, a positive radius and an arc "
                              "of 0-360 degrees")  # fmt: skip

    @property
    def names(self) -> list[str]:
        """Sensor names, ``kinect1`` .. ``kinectN`` along the arc."""
        return [f"kinect{i + 1}" for i in range(self.sensors)]

    @property
    def reference(self) -> int:
        """Index of the reference, the centre sensor."""
        return self.sensors // 2

    def poses(self) -> np.ndarray:
        """``(N, 4, 4)`` camera-to-world transforms; camera axes as Kinect v2's: x to the
        sensor's left, y up, z out of the sensor toward the subject."""
        angles = np.radians(np.linspace(-self.arc_deg / 2, self.arc_deg / 2, self.sensors)
                            if self.sensors > 1 else np.zeros(1))  # fmt: skip
        poses = np.tile(np.eye(4), (self.sensors, 1, 1))
        for pose, angle in zip(poses, angles, strict=True):
            position = np.array([self.radius_m * np.sin(angle), self.height_m,
                                 self.radius_m * np.cos(angle)])  # fmt: skip
            forward = np.array([0.0, self.aim_height_m, 0.0]) - position
            forward /= np.linalg.norm(forward)
            left = np.cross([0.0, 1.0, 0.0], forward)
            left /= np.linalg.norm(left)
            pose[:3, :3] = np.column_stack([left, np.cross(forward, left), forward])
            pose[:3, 3] = position
        return poses

    def to_reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The true extrinsics: each camera's frame to the reference camera's ``(N, 4, 4)``
        (a Kinect's ``to_global``), and the world's ``(4, 4)`` (the mocap's)."""
        poses = self.poses()
        world = np.linalg.inv(poses[self.reference])
        return world @ poses, world
