"""Clock offsets between Kinects, estimated from the motion they all saw.

Each Kinect runs on its own PC and clock. The body's mean joint speed is the same signal in
every sensor whatever its pose (speed is invariant to the unknown rigid transform), so:

1. coarse: cross-correlate the speed signals, resampled on a common step, and take the lag
   of the highest correlation (FFT, so an hour costs milliseconds);
2. fine: with the coarse offset applied, pair each reference frame with the other sensor's
   nearest frame and shift by the median of their timestamp differences, so paired frames
   coincide (the coarse lag is only as fine as the resampling step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from converters.schema import TRACKED, positions_array, take_rows, tracking_array
from kinlog.session.sync import SourceFrames

# Resampling step of the speed signals, and the least overlap (share of the shorter
# recording) a lag must leave for its correlation to count.
STEP_NS = 1_000_000_000 // 30
MIN_OVERLAP = 0.5
SMOOTH_STEPS = 7  # ~0.23 s moving average
CHUNK_ROWS = 4096


@dataclass(frozen=True)
class OffsetEstimate:
    """A sensor's estimated clock offset to the reference (add to its device time)."""

    coarse_ns: int
    offset_ns: int
    correlation: float  # peak normalised cross-correlation, 1 = identical speed profiles
    pairs: int  # frames paired in the refinement


def speed_signal(table: pa.Table, frames: SourceFrames) -> np.ndarray:
    """Mean joint speed (m/s) between each frame and the one before it, over joints tracked in
    both (NaN where none is, and for the first frame); read a chunk of rows at a time."""
    speeds = np.full(len(frames.rows), np.nan)
    previous: tuple[np.ndarray, np.ndarray] | None = None
    for start in range(0, len(frames.rows), CHUNK_ROWS):
        rows = frames.rows[start : start + CHUNK_ROWS]
        taken = take_rows(table, rows)
        pos = positions_array(taken).astype(np.float64)
        ok = tracking_array(taken) == TRACKED  # inferred joints jump: their speed is noise
        if previous is not None:
            pos, ok = np.concatenate([previous[0], pos]), np.concatenate([previous[1], ok])
        step = np.linalg.norm(np.diff(pos, axis=0), axis=2)
        both = ok[1:] & ok[:-1]
        with np.errstate(invalid="ignore"):
            mean_step = np.where(both, step, 0).sum(1) / both.sum(1)
        t = frames.times_ns[max(start - 1, 0) : start + len(rows)]
        first = start if previous is not None else start + 1
        speeds[first : start + len(rows)] = mean_step / (np.diff(t) / 1e9)
        previous = (pos[-1:], ok[-1:])
    return speeds


def _resampled(times_ns: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The signal on a uniform STEP_NS grid from its first frame, low-passed over
    SMOOTH_STEPS steps (frame-to-frame speed is mostly depth noise; motion is slower) and
    z-normalised."""
    good = np.isfinite(values)
    grid = np.arange(times_ns[0], times_ns[-1] + 1, STEP_NS)
    signal = np.interp(grid, times_ns[good], values[good])
    signal = np.convolve(signal, np.ones(SMOOTH_STEPS) / SMOOTH_STEPS, mode="same")
    std = signal.std()
    return (signal - signal.mean()) / (std if std > 0 else 1.0)


def coarse_offset(ref: tuple[np.ndarray, np.ndarray],
                  other: tuple[np.ndarray, np.ndarray]) -> tuple[int, float]:  # fmt: skip
    """Offset (ns) to add to ``other``'s clock so its speed profile lines up with ``ref``'s,
    and the normalised correlation at that lag. Each argument: (times, speeds)."""
    return coarse_offsets(ref, other, 1)[0]


def coarse_offsets(
    ref: tuple[np.ndarray, np.ndarray],
    other: tuple[np.ndarray, np.ndarray],
    count: int,
    separation_ns: int = 500_000_000,
) -> list[tuple[int, float]]:
    """The ``count`` best offsets (ns) of ``other`` relative to ``ref``, best first, each a
    local peak at least ``separation_ns`` from the better ones, with its correlation: a
    periodic motion correlates at multiples of its period, and calibration tells those
    apart (the wrong ones pair different poses)."""
    a, b = _resampled(*ref), _resampled(*other)
    size = 1 << int(np.ceil(np.log2(len(a) + len(b))))
    corr = np.fft.irfft(np.fft.rfft(a, size) * np.conj(np.fft.rfft(b, size)), size)
    # corr[m] = sum_n a[n + m] b[n]: lags from -(len(b)-1) to len(a)-1, wrapped.
    lags = np.r_[np.arange(0, len(a)), np.arange(-(len(b) - 1), 0)]
    values = np.r_[corr[: len(a)], corr[size - (len(b) - 1) :]]
    overlap = np.minimum(len(a), lags + len(b)) - np.maximum(0, lags)
    usable = overlap >= MIN_OVERLAP * min(len(a), len(b))
    normalised = np.where(usable, values / np.maximum(overlap, 1), -np.inf)
    base = int(ref[0][0] - other[0][0])
    out: list[tuple[int, float]] = []
    order = np.argsort(lags)  # lags in order, to find local maxima
    sorted_values = normalised[order]
    peak = np.ones(len(order), dtype=bool)
    peak[1:] &= sorted_values[1:] >= sorted_values[:-1]
    peak[:-1] &= sorted_values[:-1] >= sorted_values[1:]
    local = np.zeros(len(order), dtype=bool)
    local[order] = peak
    ranked = np.argsort(-normalised)
    for best in [int(ranked[0]), *(int(i) for i in ranked[1:] if local[i])]:
        if not np.isfinite(normalised[best]) or len(out) == count:
            break
        offset = base + int(lags[best]) * STEP_NS
        if all(abs(offset - o) >= separation_ns for o, _ in out):
            out.append((offset, float(normalised[best])))
    return out or [(base, float("nan"))]


def refine_offset(ref_times: np.ndarray, times: np.ndarray, offset_ns: int) -> tuple[int, int]:
    """Shift ``offset_ns`` by the median difference between each reference frame and the
    nearest frame of the other sensor (pairs within half a step only); (offset, pairs)."""
    shifted = times + offset_ns
    idx = np.clip(np.searchsorted(shifted, ref_times), 1, len(shifted) - 1)
    before, after = shifted[idx - 1], shifted[idx]
    nearest = np.where(ref_times - before <= after - ref_times, before, after)
    diff = nearest - ref_times
    close = np.abs(diff) <= STEP_NS // 2
    if not close.any():
        return offset_ns, 0
    return offset_ns - int(np.median(diff[close])), int(close.sum())


def offset_candidates(ref: tuple[np.ndarray, np.ndarray], other: tuple[np.ndarray, np.ndarray],
                      count: int = 3) -> list[OffsetEstimate]:  # fmt: skip
    """The ``count`` best refined offsets (see `coarse_offsets`), best correlation first."""
    out = []
    for coarse, correlation in coarse_offsets(ref, other, count):
        offset, pairs = refine_offset(ref[0], other[0], coarse)
        out.append(OffsetEstimate(coarse, offset, correlation, pairs))
    return out
