"""A fused session in memory: the fused state of one method as named arrays, for notebooks.

`FusedResult` is what ``kinlog.open_session(DIR).fuse(method)`` returns: the grid times, the
fused positions and velocities with their variances, the tracking state the fused Arrow
stream would carry (2 fused from observations, 1 predicted only, 0 never observed), and on
request every per-observation diagnostic. ``to_arrow()`` gives the same table ``kinlog fuse``
writes (kinlog's schema), ``to_pandas()`` a long table, one row per frame and joint.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from converters.schema import StreamMeta, build_batch, make_schema
from fusion import BlockResult, StepResult
from kinlog.io.outputs import FUSED_SOURCE, PER_JOINT, PER_SENSOR, fused_tracking

if TYPE_CHECKING:
    import pandas as pd

DIAGNOSTICS = (*PER_SENSOR, *PER_JOINT, "fused_measurement", "innovation")
"""The result fields kept with ``diagnostics=True``: per (sensor, joint) and per joint."""


@dataclass(frozen=True)
class FusedResult:
    """One method's fusion of a session, every frame in memory (n grid frames, J joints,
    S sensors). Arrays are NumPy; positions in metres in the session's global frame."""

    method: str
    meta: StreamMeta
    """The stream's metadata: skeleton (joint names, bones), coordinates, grid rate."""
    sensors: tuple[str, ...]
    frame: np.ndarray
    """(n,) grid frame index."""
    t_ns: np.ndarray
    """(n,) grid time, ns (the reference's clock)."""
    position: np.ndarray
    """(n, J, 3) fused position, m; NaN where the joint was never observed."""
    velocity: np.ndarray
    """(n, J, 3) fused velocity, m/s (NaN for methods without one)."""
    position_variance: np.ndarray
    """(n, J) per-axis variance of the position estimate, m^2."""
    tracking_state: np.ndarray
    """(n, J) uint8: 2 fused from observations this frame, 1 predicted only, 0 none."""
    diagnostics: Mapping[str, np.ndarray] = field(default_factory=dict)
    """With ``diagnostics=True``: every name of `DIAGNOSTICS`, stacked over frames
    ((n, S, J) per observation, (n, J) or (n, J, 3) per joint); empty otherwise."""

    @property
    def joints(self) -> tuple[str, ...]:
        """Joint names, the J axis of every array."""
        return self.meta.skeleton.joints

    def __len__(self) -> int:
        return len(self.frame)

    def joint(self, name: str) -> np.ndarray:
        """(n, 3) positions of one joint by name."""
        return self.position[:, self.meta.skeleton.index(name)]

    def to_arrow(self) -> pa.Table:
        """The fused stream as a kinlog Arrow table (what ``kinlog fuse`` writes)."""
        schema = make_schema(self.meta)
        batch = build_batch(
            schema,
            FUSED_SOURCE,
            frame=self.frame,
            device_timestamp_ns=self.t_ns,
            body_id=np.zeros(len(self), dtype=np.int64),
            positions=self.position,
            tracking_state=self.tracking_state,
        )
        return pa.Table.from_batches([batch], schema=schema)

    def to_pandas(self) -> pd.DataFrame:
        """A long table: one row per frame and joint, columns ``frame``, ``t_ns``,
        ``time_s`` (from the first frame), ``joint``, ``x``, ``y``, ``z``,
        ``tracking_state`` (needs pandas)."""
        import pandas as pd

        n, j = self.tracking_state.shape
        return pd.DataFrame(
            {
                "frame": np.repeat(self.frame, j),
                "t_ns": np.repeat(self.t_ns, j),
                "time_s": np.repeat((self.t_ns - (self.t_ns[0] if n else 0)) / 1e9, j),
                "joint": pd.Categorical(np.tile(np.array(self.joints), n), self.joints),
                "x": self.position[..., 0].reshape(-1),
                "y": self.position[..., 1].reshape(-1),
                "z": self.position[..., 2].reshape(-1),
                "tracking_state": self.tracking_state.reshape(-1),
            }
        )


class FusedCollector:
    """Gathers a method's results block by block (or frame by frame) into a `FusedResult`."""

    def __init__(self, method: str, meta: StreamMeta, sensors: Sequence[str],
                 diagnostics: bool = False) -> None:  # fmt: skip
        self.method, self.meta, self.sensors = method, meta, tuple(sensors)
        self.keep = DIAGNOSTICS if diagnostics else ()
        self._kept = tuple(dict.fromkeys(("t_ns", "position", "velocity", "position_variance",
                                          "fused_measurement", *self.keep)))  # fmt: skip
        self._frames: list[np.ndarray] = []
        self._fields: dict[str, list[np.ndarray]] = {name: [] for name in self._kept}

    def add_block(self, start: int, out: BlockResult) -> None:
        """The results of grid frames ``start .. start + n`` (the block's arrays are kept,
        not copied: each block's are its own)."""
        self._frames.append(np.arange(start, start + out.n_frames, dtype=np.int64))
        for name in self._kept:
            self._fields[name].append(getattr(out, name))

    def add(self, frame: int, result: StepResult) -> None:
        """One grid frame's result."""
        self._frames.append(np.array([frame], dtype=np.int64))
        for name in self._kept:
            self._fields[name].append(np.asarray(getattr(result, name))[None])

    def result(self) -> FusedResult:
        """Everything added, stacked."""
        j = self.meta.skeleton.n_joints

        def stacked(name: str, shape: tuple[int, ...]) -> np.ndarray:
            chunks = self._fields[name]
            return np.concatenate(chunks) if chunks else np.zeros((0, *shape))

        extra: dict[str, Any] = {name: stacked(name, ()) for name in self.keep}
        position = stacked("position", (j, 3))
        return FusedResult(
            method=self.method,
            meta=self.meta,
            sensors=self.sensors,
            frame=np.concatenate(self._frames) if self._frames else np.zeros(0, np.int64),
            t_ns=stacked("t_ns", ()).astype(np.int64),
            position=position,
            velocity=stacked("velocity", (j, 3)),
            position_variance=stacked("position_variance", (j,)),
            tracking_state=fused_tracking(position, stacked("fused_measurement", (j, 3))),
            diagnostics=extra,
        )
