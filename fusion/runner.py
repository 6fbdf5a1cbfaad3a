"""What every method object is: a kernel entry of `fusion.kernel`, its constants, its rig and
the filter state it carries, behind the two entry points, ``step`` and ``run_block``."""

from __future__ import annotations

import importlib
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from fusion.block import (
    BlockResult,
    FilterState,
    FrameBlock,
    KernelParams,
    Rig,
    checked_block,
    fixed_type,
)
from fusion.config import FusionConfig
from fusion.frames import FrameGroup, check_group
from fusion.result import StepResult

Records = tuple[np.ndarray, ...]
Kernel = Callable[[Records, tuple[Any, ...], Records, Records, Records, int], None]
"""A kernel entry of `fusion.kernel` (``run_fusion``, ``run_raw``, ...): the `FrameBlock`, the
`KernelParams`, the `Rig` and the `FilterState` in, the `BlockResult` filled from row ``first``
on, each passed as ``tuple(record)`` (numba dispatches plain tuples several times faster than
NamedTuples; the kernel names them again)."""


def compiled_kernel(name: str) -> Any:
    """The function ``name`` of `fusion.kernel`, imported on first use: ``import fusion`` does
    not import numba (half a second or more), only building a method does; nothing compiles
    before the first call (then once per machine, numba's cache)."""
    return getattr(importlib.import_module("fusion.kernel"), name)


STEP_POOL_FRAMES = 32
"""Frames of output `step` allocates at once and hands out one by one: allocating 19 arrays
costs more than fusing a frame, so `step` fills row i of a 32-frame `BlockResult` and returns
views of it. Each result owns its row alone (no row is ever written twice); a result kept
keeps its pool (about 0.3 MB for 5 sensors x 25 joints) alive."""


def _references(records: Records, indices: Sequence[int]) -> list[int]:
    """``sys.getrefcount`` of the arrays ``records[i]``, ``i`` in ``indices``, seen from here."""
    return [sys.getrefcount(records[i]) for i in indices]


_HELD_ALONE = _references((np.empty(0),), (0,))[0]
"""What `_references` gives for an array that only its tuple holds."""


class OutputPool:
    """Output arrays of `KernelMethod.run_block`, written again once nobody holds them.

    Why: a session's blocks are fused, logged and dropped one after another, and fresh arrays
    (about 9 MB a block of 1024 frames with 5 sensors and 25 joints) are fresh pages to the
    operating system, which faults and zeroes each one on its first write: about a tenth of
    the kernel's time. Reuse is decided by reference count, so it is safe: a result, a view
    of it or an Arrow array on its buffer holds a reference to the arrays it came from, and
    arrays still referenced anywhere are never handed out again (the read-only constants of
    absent intermediates, `BlockResult.empty`, are never written, so they do not count). One
    pool serves the whole process (every method of a session, and the many methods and
    sessions of ``tune`` and ``curate``). It keeps track of at most ``max_bytes`` of arrays,
    in use or not, and lets the least recently handed out go past that: what it holds beyond
    what its callers hold is at most that much, and as long as a pipeline's blocks in flight
    fit, no block of it is fresh after the first few."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._held: list[tuple[tuple[int, int, tuple[str, ...]], Records, tuple[int, ...]]] = []
        """Least recently handed out first: the sensors, joints and absent fields, the arrays
        (`BlockResult` order) and the positions of those that are written."""
        self._lock = threading.Lock()

    def take(
        self, n_frames: int, n_sensors: int, n_joints: int,
        absent: Mapping[str, object] | None = None,
    ) -> BlockResult:  # fmt: skip
        """A `BlockResult` to fill for ``n_frames`` frames (``absent`` as in
        `BlockResult.empty`): the first rows of arrays no one else holds, of the same
        sensors, joints and absent fields and at least as many frames (the most recently
        used such, the likeliest still in the CPU's cache), else fresh ones."""
        key = (n_sensors, n_joints, tuple(sorted(absent or ())))
        with self._lock:
            for i in range(len(self._held) - 1, -1, -1):
                held_key, held, written = self._held[i]
                if (
                    held_key == key
                    and held[0].shape[0] >= n_frames
                    and max(_references(held, written)) <= _HELD_ALONE
                ):
                    self._held.append(self._held.pop(i))
                    return BlockResult(*(array[:n_frames] for array in held))
            fresh = BlockResult.empty(n_frames, n_sensors, n_joints, absent)
            written = tuple(i for i, array in enumerate(fresh) if array.flags.writeable)
            self._held.append((key, tuple(fresh), written))
            while self._bytes() > self.max_bytes:
                del self._held[0]
            return BlockResult(*fresh)

    def _bytes(self) -> int:
        """The bytes of the written arrays held."""
        return sum(held[i].nbytes for _, held, written in self._held for i in written)


OUTPUTS = OutputPool(max_bytes=64 * 2**20)
"""The process's `OutputPool`: room for seven of ``default``'s output blocks of 1024 frames, 5
sensors and 25 joints (9 MB each; a raw baseline's take an eighth of that): a recording's
methods for the block being logged and the one fused ahead of it, with room to spare."""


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
        kernel: str,
        params: KernelParams,
        rig: Rig,
        absent: Mapping[str, object] | None = None,
    ) -> None:
        self.config = config
        self.absent = dict(absent or {})
        """The result fields the kernel does not compute, with their value (NaN, 0, False):
        read-only constants in every result (`BlockResult.empty`)."""
        self.n_sensors, self.n_joints = n_sensors, n_joints
        self._state = FilterState.start(config, n_joints)
        self.params = params
        """The constants the kernel runs with."""
        self.rig = rig
        """The rig the kernel runs with (no pairs, zero coordinates without a geometry)."""
        self._kernel: Kernel = compiled_kernel(kernel)
        """The entry of `fusion.kernel` named ``kernel``."""
        self._fixed = (tuple(params), tuple(rig), tuple(self._state))
        """The records that do not change between calls, as the kernel takes them."""
        self._pool = BlockResult.empty(0, n_sensors, n_joints, self.absent)
        self._pool_records: Records = tuple(self._pool)
        self._pool_rows: list[dict[str, np.ndarray]] = []
        self._pool_used = 0

    @property
    def state(self) -> FilterState:
        """The filter state, carried between frames and blocks (the posterior between them);
        the kernel updates its arrays in place."""
        return self._state

    def step(self, group: FrameGroup) -> StepResult:
        """Fuse one frame group and advance the state to its time. The result's arrays are
        its own (see `STEP_POOL_FRAMES`)."""
        check_group(group, self.n_sensors, self.n_joints)  # FrameGroup checked the rest
        block = FrameBlock(
            t_ns=np.array([group.t_ns], dtype=np.int64),
            positions=fixed_type(group.positions, np.float64)[None],
            tracking_state=fixed_type(group.tracking_state, np.uint8)[None],
            valid=fixed_type(group.valid, np.bool_)[None],
        )
        if self._pool_used == self._pool.n_frames:
            self._pool = BlockResult.empty(
                STEP_POOL_FRAMES, self.n_sensors, self.n_joints, self.absent
            )
            self._pool_records = tuple(self._pool)
            self._pool_rows = self._pool.frame_arrays()
            self._pool_used = 0
        row, self._pool_used = self._pool_used, self._pool_used + 1
        self._kernel(tuple(block), *self._fixed, self._pool_records, row)
        t_ns, dt_s = self._pool.t_ns[row], self._pool.dt_s[row]
        return StepResult(t_ns=int(t_ns), dt_s=float(dt_s), **self._pool_rows[row])

    def run_block(self, block: FrameBlock) -> BlockResult:
        """Fuse the frames of ``block`` in order, advancing the state to its last frame; every
        intermediate of every frame, in arrays no other live object shares (`OUTPUTS`)."""
        block = checked_block(block, self.n_sensors, self.n_joints)
        out = OUTPUTS.take(block.n_frames, self.n_sensors, self.n_joints, self.absent)
        self._kernel(tuple(block), *self._fixed, tuple(out), 0)
        return out

    def covariances(self) -> np.ndarray:
        """(J, n, n) per-axis covariance of every joint now, n = 2 (constant velocity) or 1."""
        return self.state.covariances(self.config.motion_model == "constant_velocity")
