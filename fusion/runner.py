"""What every method object is: a kernel function of `fusion.kernel`, its constants, its rig and
the filter state it carries, behind the two entry points, ``step`` and ``run_block``."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fusion.block import BlockResult, FilterState, FrameBlock, Rig, checked_block
from fusion.config import FusionConfig
from fusion.frames import FrameGroup, check_group
from fusion.result import StepResult

Kernel = Callable[[FrameBlock, np.ndarray, Rig, FilterState, BlockResult], None]
"""A block kernel of `fusion.kernel`: frames, params, rig and state in, ``out`` filled."""


class KernelMethod:
    """A fusion method run by one compiled kernel, streaming or a block at a time.

    ``step(group)`` fuses one frame group (live use); ``run_block(block)`` fuses a block of n
    frames in one compiled call and returns every intermediate with a leading frame axis. Both
    advance the same `FilterState`, so they can be mixed, and a session cut into blocks of any
    size gives the same results as one fed frame by frame: memory stays that of one block."""

    def __init__(
        self,
        config: FusionConfig,
        n_sensors: int,
        n_joints: int,
        kernel: Kernel,
        params: np.ndarray,
        rig: Rig,
    ) -> None:
        self.config = config
        self.n_sensors, self.n_joints = n_sensors, n_joints
        self.state = FilterState.start(config, n_joints)
        """The filter state, carried between frames and blocks (the posterior between them)."""
        self._kernel, self._params, self._rig = kernel, params, rig

    def step(self, group: FrameGroup) -> StepResult:
        """Fuse one frame group and advance the state to its time."""
        check_group(group, self.n_sensors, self.n_joints)
        return self.run_block(FrameBlock.from_group(group)).frame(0)

    def run_block(self, block: FrameBlock) -> BlockResult:
        """Fuse the frames of ``block`` in order, advancing the state to its last frame; every
        intermediate of every frame, in fresh arrays."""
        block = checked_block(block, self.n_sensors, self.n_joints)
        out = BlockResult.empty(block.n_frames, self.n_sensors, self.n_joints)
        self._kernel(block, self._params, self._rig, self.state, out)
        return out

    def covariances(self) -> np.ndarray:
        """(J, n, n) per-axis covariance of every joint now, n = 2 (constant velocity) or 1."""
        return self.state.covariances(self.config.motion_model == "constant_velocity")
