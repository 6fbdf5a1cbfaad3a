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

import queue
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import TypeVar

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


Item = TypeVar("Item")

_DONE = object()
"""What the producer thread of `ahead` queues after the last item."""


def ahead(items: Iterator[Item], depth: int = 1) -> Iterator[Item]:
    """``items`` in their order, each made in a background thread while the caller works on
    the one before: at most ``depth`` items are made ahead of the one the caller holds, so
    memory stays that of ``depth + 1`` items.

    Why: a session's blocks are gathered with numpy and fused by kernels that release the
    GIL, so on a machine with two cores the next block is read and fused while the recorder
    builds and sends the Rerun columns of this one. The first item is made in the caller's
    thread, so what a pipeline checks and warns about on start-up reaches the caller as
    before; an exception of the producer is raised in the caller at the item it stopped at,
    and leaving the loop early (``break``, an error, Ctrl-C) stops the producer after the
    item it is making."""
    try:
        first = next(items)
    except StopIteration:
        return
    made: queue.SimpleQueue[object] = queue.SimpleQueue()
    room = threading.Semaphore(depth)  # one permit per item made and not yet taken
    stop = threading.Event()

    def produce() -> None:
        try:
            while not stop.is_set():
                if not room.acquire(timeout=0.1):
                    continue
                if stop.is_set():
                    break
                item = next(items, _DONE)
                made.put(item)
                if item is _DONE:
                    break
                del item
        except BaseException as error:
            made.put(_Failed(error))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()  # a generator's own clean-up, in the thread that ran it

    producer = threading.Thread(target=produce, name="kinlog-ahead", daemon=True)
    producer.start()
    try:
        yield first
        del first
        while True:
            item = made.get()
            room.release()
            if item is _DONE:
                return
            if isinstance(item, _Failed):
                raise item.error
            yield item  # type: ignore[misc]
            del item
    finally:
        stop.set()
        room.release()
        producer.join()


@dataclass(frozen=True)
class _Failed:
    """The exception that ended `ahead`'s producer thread, for the caller to raise."""

    error: BaseException


def finite_xyz(points: np.ndarray) -> np.ndarray:
    """(...) bool: the point (..., 3) has three finite coordinates; what
    ``np.isfinite(points).all(-1)`` says, an order of magnitude faster (numpy reduces a
    trailing axis of three slowly, and the recorder asks this of every point it logs)."""
    return np.isfinite(points[..., 0]) & np.isfinite(points[..., 1]) & np.isfinite(points[..., 2])
