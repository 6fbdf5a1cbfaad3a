"""A block of a session's grid frames as arrays (`SessionBlock`), and the queue that regroups
blocks into the chunks a writer wants (`RowQueue`).

`Session.run` and `Session.blocks` yield `SessionBlock`s: the observations as one
`fusion.FrameBlock` and each method's results as one `fusion.BlockResult`, every array with
a leading frame axis, as the kernel reads and writes them. Per-frame objects (`FrameGroup`,
`StepResult`) are built from them only when asked for (``groups``, ``results``): the
recorder, evaluation and the writers work on the arrays, so no per-frame Python runs in
them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from fusion import BlockResult, FrameBlock, FrameGroup, StepResult


@dataclass(frozen=True)
class SessionBlock:
    """Consecutive grid frames ``start .. start + len(block)`` of a session: their
    observations and each method's results, as arrays with a leading frame axis."""

    start: int
    """Grid index of the block's first frame."""
    observations: FrameBlock
    """Every Kinect's view of the body on these frames, in the global frame, as observed:
    an uncalibrated Kinect's entries are valid here though fusion left them out."""
    arrays: Mapping[str, BlockResult] = field(default_factory=dict)
    """Per method name, its results over the block (a smoothing method's with its smoothed
    estimate in place of the forward one); empty for a block of `Session.blocks`."""

    def __len__(self) -> int:
        return self.observations.n_frames

    @property
    def t_ns(self) -> np.ndarray:
        """(n,) grid times of the block's frames, ns."""
        return self.observations.t_ns

    @property
    def frames(self) -> range:
        """Grid indices of the block's frames."""
        return range(self.start, self.start + len(self))

    @cached_property
    def groups(self) -> list[FrameGroup]:
        """The observations one `FrameGroup` per frame (views into `observations`), built on
        first use, for code that works frame by frame."""
        block = self.observations
        return [
            FrameGroup(t, p, s, v)
            for t, p, s, v in zip(
                block.t_ns.tolist(), block.positions, block.tracking_state, block.valid,
                strict=True,
            )
        ]  # fmt: skip

    @cached_property
    def results(self) -> dict[str, list[StepResult]]:
        """Per method, one `StepResult` per frame (views into `arrays`), built on first use."""
        return {name: _step_results(out) for name, out in self.arrays.items()}


def _step_results(out: BlockResult) -> list[StepResult]:
    """Every frame of ``out`` as a `StepResult` of views (what `BlockResult.frame` gives,
    built for all frames at once)."""
    rows = out.frame_arrays()
    return [
        StepResult(t_ns=t, dt_s=dt, **row)
        for t, dt, row in zip(out.t_ns.tolist(), out.dt_s.tolist(), rows, strict=True)
    ]


class RowQueue:
    """Named arrays that share a leading row axis, queued a block at a time and taken out in
    chunks of exactly the size a writer wants (the last one shorter): the recorder and the
    fused-stream writer regroup the session's blocks this way without a per-frame loop."""

    def __init__(self) -> None:
        self._pieces: list[dict[str, np.ndarray]] = []
        self._rows = 0

    def __len__(self) -> int:
        return self._rows

    def put(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Queue ``arrays`` (each with the same number of rows; none: nothing queued)."""
        rows = {len(a) for a in arrays.values()}
        if len(rows) > 1:
            raise ValueError(f"queued arrays disagree in rows: {sorted(rows)}")
        n = rows.pop() if rows else 0
        if n:
            self._pieces.append(dict(arrays))
            self._rows += n

    def take(self, n: int | None = None) -> dict[str, np.ndarray]:
        """The first ``n`` queued rows (default: all of them) of every name, concatenated;
        empty when nothing is queued."""
        n = self._rows if n is None else min(n, self._rows)
        taken: list[dict[str, np.ndarray]] = []
        left = n
        while left:
            piece = self._pieces[0]
            size = len(next(iter(piece.values())))
            if size <= left:
                taken.append(self._pieces.pop(0))
                left -= size
            else:
                taken.append({k: v[:left] for k, v in piece.items()})
                self._pieces[0] = {k: v[left:] for k, v in piece.items()}
                left = 0
        self._rows -= n
        if not taken:
            return {}
        if len(taken) == 1:
            return taken[0]
        return {k: np.concatenate([p[k] for p in taken]) for k in taken[0]}


def finite_xyz(points: np.ndarray) -> np.ndarray:
    """(...) bool: the point (..., 3) has three finite coordinates; what
    ``np.isfinite(points).all(-1)`` says, an order of magnitude faster (numpy reduces a
    trailing axis of three slowly, and the recorder asks this of every point it logs)."""
    return np.isfinite(points[..., 0]) & np.isfinite(points[..., 1]) & np.isfinite(points[..., 2])
