"""Rauch-Tung-Striebel smoothing of a finished session: the ``smoothed`` method (docs/method.md).

The forward filter runs as it streams; `ForwardHistory` keeps, per frame, only what the
backward pass needs (each joint's posterior state and covariance, the frame interval, which
joints restarted): O(frames x joints), nothing else grows with the session. A restart breaks a
joint's chain, so each segment between restarts is smoothed on its own. The backward pass is
`fusion.kernel.rts_smooth`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fusion.block import BlockResult, FrameBlock, History, KernelParams, Rig
from fusion.config import FusionConfig
from fusion.errors import FusionError
from fusion.frames import FrameGroup
from fusion.result import StepResult
from fusion.runner import KernelMethod, compiled_kernel


@dataclass(slots=True)
class SmoothedTrack:
    """The smoothed estimate of every frame. Shapes: K frames, J joints. NaN where the forward
    filter had no estimate (a joint not yet observed), and for what the model does not have
    (velocity with the position model)."""

    t_ns: np.ndarray
    """(K,) int64 grid time of each frame, ns."""
    position: np.ndarray
    """(K, J, 3) smoothed position, m."""
    velocity: np.ndarray
    """(K, J, 3) smoothed velocity, m/s."""
    position_variance: np.ndarray
    """(K, J) smoothed position variance per axis, m^2."""
    velocity_variance: np.ndarray
    """(K, J) smoothed velocity variance per axis, (m/s)^2."""
    position_velocity_covariance: np.ndarray
    """(K, J) smoothed position-velocity covariance per axis, m^2/s."""

    def replace_estimate(self, frame: int, result: StepResult) -> StepResult:
        """A copy of the forward ``result`` of ``frame`` with its estimate (position, velocity
        and their covariance) replaced by the smoothed one; the scores, the fused measurement
        and the innovation stay the forward pass's."""
        if result.t_ns != self.t_ns[frame]:
            raise FusionError(f"result at {result.t_ns} ns is not frame {frame}")
        return dataclasses.replace(
            result,
            position=self.position[frame].copy(),
            velocity=self.velocity[frame].copy(),
            position_variance=self.position_variance[frame].copy(),
            velocity_variance=self.velocity_variance[frame].copy(),
            position_velocity_covariance=self.position_velocity_covariance[frame].copy(),
        )

    def replace_block(self, start: int, result: BlockResult) -> BlockResult:
        """`replace_estimate` of every frame of a block at once: a copy of the forward
        ``result`` of frames ``start .. start + n`` with the smoothed estimate in its position,
        velocity and covariance fields (fresh arrays); every other field is the forward
        block's own array."""
        stop = start + result.n_frames
        if stop > len(self.t_ns) or not np.array_equal(result.t_ns, self.t_ns[start:stop]):
            raise FusionError(f"the block's times are not those of frames {start} to {stop}")
        return result._replace(
            position=self.position[start:stop].copy(),
            velocity=self.velocity[start:stop].copy(),
            position_variance=self.position_variance[start:stop].copy(),
            velocity_variance=self.velocity_variance[start:stop].copy(),
            position_velocity_covariance=self.position_velocity_covariance[start:stop].copy(),
        )


_KEPT = (
    "t_ns",
    "dt_s",
    "position",
    "velocity",
    "position_variance",
    "position_velocity_covariance",
    "velocity_variance",
    "reinitialised",
    "process_noise",
    "bone_length",
)
"""The fields of a result the backward pass needs."""


class ForwardHistory:
    """Collects a forward filter's posteriors from its results, and smooths them.

    ``config`` must be the one the filter ran with (motion model and q): the backward pass
    rebuilds each frame's F and Q from it and the recorded interval."""

    def __init__(self, config: FusionConfig) -> None:
        self.config = config
        self._chunks: dict[str, list[np.ndarray]] = {name: [] for name in _KEPT}
        self._length = 0

    def __len__(self) -> int:
        return self._length

    def record(self, result: StepResult) -> None:
        """Keep the posterior of ``result``, the next frame of the session."""
        for name in _KEPT:
            self._chunks[name].append(np.array(getattr(result, name))[None])
        self._length += 1

    def record_block(self, block: BlockResult) -> None:
        """Keep the posteriors of ``block``, the next frames of the session (copies: the rest
        of the block can be dropped)."""
        for name in _KEPT:
            self._chunks[name].append(getattr(block, name).copy())
        self._length += block.n_frames

    def smooth(self, projection: tuple[Rig, KernelParams] | None = None) -> SmoothedTrack:
        """The RTS-smoothed estimate of every frame recorded so far; with ``projection``, the
        forward filter's rig and constants, and their bone projection on, each smoothed frame
        projected onto the bone lengths the filter had learned by then (smoothing each joint on
        its own would undo the rigidity the forward estimates had)."""
        if not self._length:
            raise FusionError("nothing recorded to smooth")
        kept = {name: np.concatenate(chunks) for name, chunks in self._chunks.items()}
        history = History(
            position=kept["position"],
            velocity=kept["velocity"],
            pp=kept["position_variance"],
            pv=kept["position_velocity_covariance"],
            vv=kept["velocity_variance"],
            dt_s=kept["dt_s"].astype(np.float64),
            restarted=kept["reinitialised"].astype(np.bool_),
            q=np.ascontiguousarray(kept["process_noise"], dtype=np.float64),
        )
        constant_velocity = self.config.motion_model == "constant_velocity"
        compiled_kernel("rts_smooth")(history, constant_velocity)
        if projection is not None and projection[1].bone_projection:
            rig, params = projection
            compiled_kernel("project_track")(
                history.position, history.velocity, history.pp, history.pv,
                np.ascontiguousarray(kept["bone_length"], dtype=np.float64), tuple(rig),
                tuple(params),
            )  # fmt: skip
        return SmoothedTrack(
            t_ns=kept["t_ns"].astype(np.int64),
            position=history.position,
            velocity=history.velocity,
            position_variance=history.pp,
            velocity_variance=history.vv,
            position_velocity_covariance=history.pv,
        )


class SmoothedFusion:
    """``smoothed``: a filtered method run forward, then smoothed over the whole session.

    Not a streaming method: `step` and `run_block` return the forward results (for live display
    and the per-frame diagnostics, which smoothing does not change), and after the last frame
    `finish` returns the smoothed estimate of every frame, which replaces the forward estimate
    (see `SmoothedTrack.replace_estimate`). ``config`` is the one ``forward`` filters with."""

    def __init__(self, forward: KernelMethod, config: FusionConfig) -> None:
        self.forward = forward
        self.config = config
        self.history = ForwardHistory(config)

    def step(self, group: FrameGroup) -> StepResult:
        """The forward filter's result for ``group``, recorded for `finish`."""
        result = self.forward.step(group)
        self.history.record(result)
        return result

    def run_block(self, block: FrameBlock) -> BlockResult:
        """The forward filter's results for ``block``, recorded for `finish`."""
        results = self.forward.run_block(block)
        self.history.record_block(results)
        return results

    def finish(self) -> SmoothedTrack:
        """The smoothed estimate of every frame stepped so far (projected onto the bone
        lengths when the forward filter projects its own)."""
        return self.history.smooth((self.forward.rig, self.forward.params))
