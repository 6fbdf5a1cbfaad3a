"""The frame contract: one time-grouped frame of every sensor's skeleton in the global frame."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from fusion.errors import FusionError


class TrackingState(IntEnum):
    """Kinect joint tracking state, as in the common schema's ``tracking_state`` column.

    States above ``TRACKED`` are not defined; the fusion treats them as tracked."""

    NOT_TRACKED = 0
    INFERRED = 1
    TRACKED = 2


@dataclass(slots=True)
class FrameGroup:
    """Every sensor's view of one body at one fusion-grid time (DESIGN.md, the frame contract).

    An entry (sensor s, joint j) is an observation when ``valid[s, j]`` is true, its tracking
    state is not ``NOT_TRACKED`` and its position is finite; anything else is no observation and
    never reaches a filter state (invalid entries may hold NaN positions). Construction checks
    shapes only: this is built once per frame on the hot path.
    """

    t_ns: int
    """Grid time of the group on the session clock, ns."""
    positions: np.ndarray
    """(S, J, 3) float64 joint positions in the global frame, m; sensors in manifest order."""
    tracking_state: np.ndarray
    """(S, J) uint8 `TrackingState` values."""
    valid: np.ndarray
    """(S, J) bool: the sensor contributed this joint to the group."""

    def __post_init__(self) -> None:
        try:
            shape = self.positions.shape
            consistent = (
                len(shape) == 3
                and shape[2] == 3
                and self.tracking_state.shape == shape[:2]
                and self.valid.shape == shape[:2]
            )
        except AttributeError as err:
            raise FusionError("FrameGroup fields must be numpy arrays") from err
        if not consistent:
            raise FusionError(
                f"FrameGroup shapes disagree: positions {shape} (want (S, J, 3)), "
                f"tracking_state {self.tracking_state.shape} and valid {self.valid.shape} "
                "(want (S, J))"
            )


def check_group(group: FrameGroup, n_sensors: int, n_joints: int) -> None:
    """Raise `FusionError` unless ``group`` has the sensors and joints a method was built for."""
    if group.valid.shape != (n_sensors, n_joints):
        raise FusionError(
            f"frame group has (sensors, joints) = {group.valid.shape}, "
            f"the method was built for {(n_sensors, n_joints)}"
        )
