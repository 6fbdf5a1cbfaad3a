"""Error metrics of one method against truth: 3D error, PCK, jitter by the three-point second
difference, bone-length std, coverage; folded chunk by chunk into moments so memory never
holds a session."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from converters.skeletons import SkeletonModel

PCK_THRESHOLDS_CM = (5.0, 10.0)


class Stats(NamedTuple):
    """Error metrics of one joint or of a joint set (see the module docstring)."""

    mean_cm: float
    std_cm: float
    rmse_cm: float
    pck5: float
    pck10: float
    jitter_ms2: float
    samples: int
    coverage: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, NaN as null."""
        return {k: v if k == "samples" else json_number(v) for k, v in self._asdict().items()}


def second_difference(times_ns: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(n - 2, ...) acceleration at the interior samples by the three-point formula, exact for
    a parabola whatever the spacing; positions (n, ..., 3) m, times ns."""
    dt = np.diff(times_ns).astype(np.float64) / 1e9
    shape = (-1,) + (1,) * (positions.ndim - 1)
    velocity = np.diff(positions, axis=0) / dt.reshape(shape)
    return 2.0 * np.diff(velocity, axis=0) / (dt[1:] + dt[:-1]).reshape(shape)


@dataclass(frozen=True)
class MethodMetrics:
    """One method over one session (or averaged over sessions)."""

    overall: Stats
    per_joint: dict[str, Stats]
    bone_std_cm: float
    per_bone_std_cm: dict[str, float]
    predicted: Stats
    """The joint-frames the method only predicted (see `MethodTrace`); its coverage is their
    share of the joint-frames with truth."""

    def to_dict(self) -> dict[str, Any]:
        """The overall stats at top level, then per joint (means, and everything) and bone."""
        return {
            **self.overall.to_dict(),
            "bone_std_cm": json_number(self.bone_std_cm),
            "predicted": self.predicted.to_dict(),
            "per_joint_cm": {j: json_number(s.mean_cm) for j, s in self.per_joint.items()},
            "per_joint": {j: s.to_dict() for j, s in self.per_joint.items()},
            "per_bone_std_cm": {b: json_number(v) for b, v in self.per_bone_std_cm.items()},
        }


def mean_metrics(runs: Sequence[MethodMetrics]) -> MethodMetrics:
    """Every metric averaged over ``runs`` (sessions, each weighing the same, as the paper
    averages its activities), ignoring runs without a value; samples add up."""
    joints = list(dict.fromkeys(j for r in runs for j in r.per_joint))
    bones = list(dict.fromkeys(b for r in runs for b in r.per_bone_std_cm))
    return MethodMetrics(
        _mean_stats([r.overall for r in runs]),
        {j: _mean_stats([r.per_joint[j] for r in runs if j in r.per_joint]) for j in joints},
        _mean([r.bone_std_cm for r in runs]),
        {b: _mean([r.per_bone_std_cm.get(b, math.nan) for r in runs]) for b in bones},
        _mean_stats([r.predicted for r in runs]),
    )


def _mean_stats(stats: Sequence[Stats]) -> Stats:
    columns = list(zip(*stats, strict=True))
    values: dict[str, Any] = {
        name: int(sum(c)) if name == "samples" else _mean(c)
        for name, c in zip(Stats._fields, columns, strict=True)
    }
    return Stats(**values)


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def json_number(value: float, digits: int = 4) -> float | None:
    """A JSON number: rounded, None for NaN."""
    return round(float(value), digits) if math.isfinite(value) else None


class Moments:
    """Count, mean and population std per column of a stream of (n, K) arrays, NaN ignored.

    Sums are taken about each column's first finite value, so a std that is small next to the
    mean (a bone's length, a constant offset) does not vanish in cancellation."""

    def __init__(self, columns: int) -> None:
        self.count = np.zeros(columns, dtype=np.int64)
        self.sum, self.squares = np.zeros(columns), np.zeros(columns)
        self.shift = np.full(columns, np.nan)

    def add(self, values: np.ndarray) -> None:
        """Fold in the rows of ``values`` (n, K)."""
        if not len(values):
            return
        finite = np.isfinite(values)
        first = values[np.argmax(finite, axis=0), np.arange(values.shape[1])]
        unset = np.isnan(self.shift) & finite.any(axis=0)
        self.shift[unset] = first[unset]
        deviation = np.where(finite, values - self.shift, 0.0)
        self.count += finite.sum(axis=0)
        self.sum += deviation.sum(axis=0)
        self.squares += (deviation * deviation).sum(axis=0)

    def mean(self) -> np.ndarray:
        """(K,) mean per column, NaN for an empty one."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.shift + self.sum / self.count

    def std(self) -> np.ndarray:
        """(K,) population std per column, NaN for an empty one."""
        with np.errstate(invalid="ignore", divide="ignore"):
            offset = self.sum / self.count
            return np.sqrt(np.maximum(self.squares / self.count - offset * offset, 0.0))

    def pooled(self) -> tuple[int, float, float]:
        """Count, mean and std of all columns together (the law of total variance)."""
        n, full = int(self.count.sum()), self.count > 0
        if not n:
            return 0, math.nan, math.nan
        means, stds, counts = self.mean()[full], self.std()[full], self.count[full]
        mean = float(counts @ means) / n
        spread = counts @ (stds * stds + (means - mean) ** 2) / n
        return n, mean, math.sqrt(float(spread))


def _stats(
    count: int, mean_m: float, std_m: float, within: np.ndarray, jitter: float, truth_samples: int
) -> Stats:
    """Stats from the error moments (m) and the counts within the PCK thresholds."""
    if not count:
        nan = math.nan
        return Stats(nan, nan, nan, nan, nan, jitter, 0, 0.0 if truth_samples else nan)
    pck5, pck10 = (float(w) / count for w in within)
    rmse = 100.0 * math.sqrt(mean_m * mean_m + std_m * std_m)
    return Stats(
        100.0 * mean_m, 100.0 * std_m, rmse, pck5, pck10, jitter, count, count / truth_samples
    )


class MethodTrace:
    """One estimate against the truth over a session's grid, folded in a chunk at a time
    into per-joint moments of the error and the acceleration, per-bone moments of the length,
    and counts; memory does not grow with the session, except the trajectory of one joint
    (Fig. 2) when ``traced`` is given.

    The caller says which joint-frames are scored (`SCORING`): errors, bone lengths and
    accelerations count those alone. The joint-frames the method only predicted (no
    observation that frame, `observed_joints`) are scored apart too, as ``predicted``."""

    def __init__(
        self, joints: np.ndarray, bones: np.ndarray, traced: int | None = None, frames: int = 0
    ) -> None:
        self.joints, self.bones, self.traced = joints, bones, traced
        self.errors, self.accel = Moments(len(joints)), Moments(len(joints))
        self.predicted = Moments(len(joints))
        self.lengths = Moments(len(bones))
        self.within = np.zeros((len(PCK_THRESHOLDS_CM), len(joints)), dtype=np.int64)
        self.within_predicted = np.zeros_like(self.within)
        self.truth_samples = np.zeros(len(joints), dtype=np.int64)
        self.frames_with_truth = 0
        self.trajectory = None if traced is None else np.full((frames, 3), np.nan)
        self._tail_t = np.empty(0, dtype=np.int64)  # the last two frames, for the accelerations
        self._tail_p = np.empty((0, len(joints), 3))

    def add(
        self,
        start: int,
        times_ns: np.ndarray,
        estimate: np.ndarray,
        observed: np.ndarray,
        scored: np.ndarray,
        truth: np.ndarray,
    ) -> None:
        """Grid frames ``start ..`` at ``times_ns``: estimate and truth (n, J, 3), which joints
        the method observed and which are scored (n, J)."""
        if self.trajectory is not None:
            self.trajectory[start : start + len(times_ns)] = estimate[:, self.traced]
        true = truth[:, self.joints]
        errors = np.linalg.norm(estimate[:, self.joints] - true, axis=-1)
        self._fold(
            self.predicted,
            self.within_predicted,
            np.where(observed[:, self.joints], np.nan, errors),
        )
        estimate = np.where(scored[..., None], estimate, np.nan)
        est = estimate[:, self.joints]
        self._fold(self.errors, self.within, np.linalg.norm(est - true, axis=-1))
        has_truth = np.isfinite(true).all(axis=-1)
        self.truth_samples += has_truth.sum(axis=0)
        self.frames_with_truth += int(has_truth.any(axis=1).sum())
        ends = estimate[:, self.bones[:, 0]] - estimate[:, self.bones[:, 1]]
        self.lengths.add(np.linalg.norm(ends, axis=-1))
        t = np.concatenate([self._tail_t, times_ns])
        p = np.concatenate([self._tail_p, est])
        if len(t) >= 3:
            self.accel.add(np.linalg.norm(second_difference(t, p), axis=-1))
        self._tail_t, self._tail_p = t[-2:], p[-2:]

    @staticmethod
    def _fold(moments: Moments, within: np.ndarray, errors: np.ndarray) -> None:
        moments.add(errors)
        for row, threshold_cm in zip(within, PCK_THRESHOLDS_CM, strict=True):
            row += (errors <= threshold_cm / 100.0).sum(axis=0)

    def metrics(self, skeleton: SkeletonModel) -> MethodMetrics:
        """The metrics of what was added, joints and bones named from ``skeleton``."""
        means, stds, jitter = self.errors.mean(), self.errors.std(), self.accel.mean()
        per_joint = {
            skeleton.joints[j]: _stats(
                int(self.errors.count[k]),
                means[k],
                stds[k],
                self.within[:, k],
                float(jitter[k]),
                int(self.truth_samples[k]),
            )
            for k, j in enumerate(self.joints)
        }
        truth_samples = int(self.truth_samples.sum())
        overall = _pooled_stats(self.errors, self.within, self.accel.pooled()[1], truth_samples)
        predicted = _pooled_stats(self.predicted, self.within_predicted, math.nan, truth_samples)
        per_bone = {
            f"{skeleton.joints[a]}-{skeleton.joints[b]}": 100.0 * float(s)
            for (a, b), s in zip(self.bones, self.lengths.std(), strict=True)
        }
        bone_std = _mean(list(per_bone.values()))
        return MethodMetrics(overall, per_joint, bone_std, per_bone, predicted)


def _pooled_stats(moments: Moments, within: np.ndarray, jitter: float, truth_samples: int) -> Stats:
    """Stats over every joint of ``moments`` together."""
    count, mean, std = moments.pooled()
    return _stats(count, mean, std, within.sum(axis=1), jitter, truth_samples)
