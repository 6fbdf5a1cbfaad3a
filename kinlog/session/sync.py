"""Sync: every Kinect's frames on the session clock and the reference's frame grid.

The frame contract (docs/design.md): fusion frames sit on a grid at the reference's nominal
rate, so a dropped or dead reference removes no frame; each sensor contributes its nearest
frame to a grid time (within half an interval by construction), and a group's timestamp is
the grid time.

Everything here works on timestamps and row indices only (8 bytes per frame and sensor), so a
plan for an hour of five Kinects is a few MB; positions are read later, a chunk at a time.
Every input row ends up matched to a grid frame or counted under an unmatched reason.

Dirty clocks cannot explode: timestamps plus offsets are range-checked before any sum
(``session_times``), rates must be finite and plausible, and a gap longer than
``max_gap_s`` (default ``MAX_GAP_S``) between consecutive frames of every sensor splits the
grid into **segments** instead of filling the gap with empty frames: a timestamp jump of
1e17 ns gives two segments of real frames, not 3e9 empty ones. Grid frame indices keep
counting across segments; each segment is phased on the reference's first frame in it.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from kinlog.errors import KinlogError

# Reasons an input row is not used, as the report spells them.
DUPLICATE = "duplicate (same timestamp and body as an earlier row)"
OTHER_BODY = "other body (not the fused subject)"
COLLISION = "another frame of this sensor was nearer the same grid time"

MAX_GAP_S = 5.0  # a longer silence of every sensor splits the grid into segments
MIN_RATE_HZ, MAX_RATE_HZ = 0.1, 10_000.0  # plausible sensor rates
SAFE_NS = 1 << 62  # session times stay within +-2^62 ns, far from int64's wrap


def session_times(name: str, timestamps: np.ndarray, clock_offset_ns: int) -> np.ndarray:
    """A source's timestamps on the session clock (``+ clock_offset_ns``), refused with one
    line when the sum would leave +-2^62 ns (a corrupt timestamp or offset), before it can
    wrap."""
    ts = np.asarray(timestamps, dtype=np.int64)
    if len(ts):
        low, high = int(ts.min()) + int(clock_offset_ns), int(ts.max()) + int(clock_offset_ns)
        if low < -SAFE_NS or high > SAFE_NS:
            raise KinlogError(
                f"source {name!r}: timestamps plus clock offset {clock_offset_ns} ns span "
                f"{low} .. {high} ns, beyond +-2^62 ns; fix the offset or the timestamps"
            )
    return ts + np.int64(clock_offset_ns)


def check_rate(rate_hz: float, what: str) -> float:
    """A rate that is finite and between MIN_RATE_HZ and MAX_RATE_HZ, else one line."""
    if not (np.isfinite(rate_hz) and MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ):
        raise KinlogError(f"{what}: rate {rate_hz!r} Hz is not plausible "
                          f"({MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz)")  # fmt: skip
    return float(rate_hz)


@dataclass
class SourceFrames:
    """One sensor's frames of the fused body, sorted on the session clock."""

    name: str
    times_ns: np.ndarray  # (F,) int64 session-clock time of each frame, ascending
    rows: np.ndarray  # (F,) int32 row of the frame in the source's table
    body_id: int | None
    rows_in: int
    unmatched: Counter[str] = field(default_factory=Counter)
    out_of_order: int = 0  # frames whose timestamp was below the one before them in the file


def main_body(body_ids: np.ndarray) -> int | None:
    """The fused subject of a source: the body id with the most rows (ties: the lowest id).

    Kinects give a new id after a track is lost; associating bodies across ids and sensors is
    the calibration/association step's job, this rule just picks the dominant track.
    """
    if len(body_ids) == 0:
        return None
    ids, counts = np.unique(body_ids, return_counts=True)
    return int(ids[np.argmax(counts)])


def source_frames(name: str, table: pa.Table, clock_offset_ns: int, body: int | None = None,
                  select: np.ndarray | None = None) -> SourceFrames:  # fmt: skip
    """Pick the fused body's rows, drop exact duplicates, sort by time, count what is left out.

    ``select`` marks the rows of the fused body (from association; ``body`` then names it);
    without it, the rows whose body id is ``body``, by default the source's main body."""
    ts = session_times(name, table.column("timestamp_ns").to_numpy(), clock_offset_ns)
    ids = table.column("body_id").to_numpy()
    chosen = (main_body(ids) if body is None else body) if select is None else body
    frames = SourceFrames(name, np.empty(0, np.int64), np.empty(0, np.int32), chosen, len(ts))
    mine = np.flatnonzero(ids == chosen if select is None else select)
    if len(mine) < len(ts):
        frames.unmatched[OTHER_BODY] = len(ts) - len(mine)
    if len(mine) == 0:
        return frames
    t_mine = ts[mine]
    frames.out_of_order = int(np.count_nonzero(np.diff(t_mine) < 0))
    order = np.argsort(t_mine, kind="stable")
    t_sorted = t_mine[order]
    first = np.r_[True, np.diff(t_sorted) != 0]
    if not first.all():
        frames.unmatched[DUPLICATE] = int(np.count_nonzero(~first))
    frames.times_ns = t_sorted[first]
    frames.rows = mine[order][first].astype(np.int32)  # a table of 2^31 rows is not a session
    return frames


@dataclass
class Grid:
    """The fusion frame grid: ``t_k = anchor + round(k * period)`` for k in [0, frames)
    within one segment; ``segments`` holds each segment's (first frame, anchor ns), the
    first being (0, ``anchor_ns``). A single-segment grid is the plain formula."""

    anchor_ns: int
    period_ns: float
    frames: int
    segments: tuple[tuple[int, int], ...] = ()

    def __post_init__(self) -> None:
        if not self.segments:
            self.segments = ((0, self.anchor_ns),)

    @property
    def rate_hz(self) -> float:
        """Grid rate, the reference's nominal rate."""
        return 1e9 / self.period_ns

    def segment_starts(self) -> list[int]:
        """First grid frame of every segment (0 first)."""
        return [k for k, _ in self.segments]

    def segment_bounds(self) -> list[tuple[int, int]]:
        """[start, stop) grid frames of every segment."""
        starts = self.segment_starts()
        return list(zip(starts, [*starts[1:], self.frames], strict=True))

    def times(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Grid times (ns) of frames [start, stop)."""
        k = np.arange(start, self.frames if stop is None else stop)
        starts = np.array(self.segment_starts(), dtype=np.int64)
        anchors = np.array([a for _, a in self.segments], dtype=np.int64)
        seg = np.clip(np.searchsorted(starts, k, side="right") - 1, 0, len(starts) - 1)
        return anchors[seg] + np.round((k - starts[seg]) * self.period_ns).astype(np.int64)

    def to_dict(self) -> list[dict[str, int]]:
        """The segments as ``sync --json`` lists them."""
        return [{"start_frame": k, "frames": stop - k, "start_ns": a}
                for (k, a), (_, stop) in zip(self.segments, self.segment_bounds(),
                                             strict=True)]  # fmt: skip


def _segment_spans(times: list[np.ndarray], max_gap_ns: float) -> list[tuple[int, int]]:
    """[first, last] session times of the stretches where some sensor has a frame at least
    every ``max_gap_ns``: the union of every sensor's times, cut at longer silences."""
    every = np.sort(np.concatenate(times))
    cut = np.flatnonzero(np.diff(every) > max_gap_ns)
    firsts = np.r_[every[0], every[cut + 1]]
    lasts = np.r_[every[cut], every[-1]]
    return list(zip(firsts.tolist(), lasts.tolist(), strict=True))


def make_grid(sources: list[SourceFrames], reference: int, rate_hz: float | None,
              max_gap_s: float = MAX_GAP_S) -> Grid:  # fmt: skip
    """A grid at the reference's rate, phased on its first frame, spanning every sensor;
    cut into segments at gaps longer than ``max_gap_s`` (module docstring).

    ``rate_hz`` is the reference's nominal rate (from its file's metadata); without one, the
    median interval of its frames.
    """
    ref = sources[reference].times_ns
    if rate_hz is None:
        if len(ref) < 2:
            raise ValueError("the reference has too few frames to measure its rate")
        step = float(np.median(np.diff(ref)))
        if not step > 0:
            raise KinlogError("the reference's frames have no time between them: no rate")
        rate_hz = 1e9 / step
    period = 1e9 / check_rate(rate_hz, f"reference {sources[reference].name!r}")
    if not max_gap_s > 0:
        raise KinlogError(f"max gap must be positive, got {max_gap_s!r} s")
    nonempty = [s.times_ns for s in sources if len(s.times_ns)]
    if not nonempty:
        return Grid(0, period, 0)
    segments: list[tuple[int, int]] = []
    frames = 0
    for first, last in _segment_spans(nonempty, max(max_gap_s * 1e9, 2 * period)):
        inside = ref[(ref >= first) & (ref <= last)] if len(ref) else ref
        phase = int(inside[0]) if len(inside) else first
        k_first = int(np.floor((first - phase) / period + 0.5))
        k_last = int(np.floor((last - phase) / period + 0.5))
        segments.append((frames, phase + round(k_first * period)))
        frames += k_last - k_first + 1
    return Grid(segments[0][1], period, frames, tuple(segments))


@dataclass
class SyncPlan:
    """Which row of each sensor feeds each grid frame (-1: none), and the accounting."""

    grid: Grid
    sources: list[SourceFrames]
    rows: np.ndarray  # (S, frames) int32 row index into each source's table, -1 if none
    bodies: dict[str, object] = field(default_factory=dict)  # association's summary

    @property
    def times_ns(self) -> np.ndarray:
        """(S, frames) int64 the matched frame's session time (0 if none), looked up in the
        sources' frames when asked (`pairs`): not kept, it would be the plan's largest
        array after ``rows`` (8 bytes per sensor and grid frame, 4 MB at 60 minutes)."""
        times = np.zeros(self.rows.shape, dtype=np.int64)
        for s, src in enumerate(self.sources):
            matched = self.rows[s] >= 0
            if matched.any():
                order = np.argsort(src.rows, kind="stable")
                where = np.searchsorted(src.rows, self.rows[s, matched], sorter=order)
                times[s, matched] = src.times_ns[order[where]]
        return times

    def pairs(self) -> dict[str, dict[str, float | int | None]]:
        """Per pair of sensors, their matched frames' timestamp difference (b minus a)."""
        out: dict[str, dict[str, float | int | None]] = {}
        times = self.times_ns
        for a in range(len(self.sources)):
            for b in range(a + 1, len(self.sources)):
                both = (self.rows[a] >= 0) & (self.rows[b] >= 0)
                diff_ms = (times[b, both] - times[a, both]) / 1e6
                key = f"{self.sources[a].name}/{self.sources[b].name}"
                matched: dict[str, int | float | None] = {"matched": int(both.sum())}
                out[key] = matched | (
                    {"median_ms": round(float(np.median(diff_ms)), 4),
                     "min_ms": round(float(diff_ms.min()), 4),
                     "max_ms": round(float(diff_ms.max()), 4)}
                    if both.any() else {"median_ms": None, "min_ms": None, "max_ms": None}
                )  # fmt: skip
        return out

    def coverage(self, span_ns: tuple[int, int], what: str,
                 sensors: np.ndarray | None = None) -> dict[str, object]:  # fmt: skip
        """How much of a span (the mocap's take, or the sources') the grid covers with
        observations: ``span_frames`` frames at the grid rate fit in it, ``observed_frames``
        grid frames inside it hold a row of the body from one of ``sensors`` (a bool mask
        over the sensor axis; default every one). Counted against the span, not the grid,
        so a sensor that lost a third of the take shows as a third missing."""
        start, stop = span_ns
        span_frames = round((stop - start) / self.grid.period_ns) + 1 if stop >= start \
            else 0  # fmt: skip
        t = self.grid.times()
        inside = (t >= start - self.grid.period_ns / 2) & (t <= stop + self.grid.period_ns / 2)
        rows = self.rows if sensors is None else self.rows[sensors]
        observed = int(np.count_nonzero(inside & (rows >= 0).any(axis=0)))
        observed = min(observed, span_frames)
        return {"span": what, "span_s": round((stop - start) / 1e9, 3),
                "span_frames": span_frames, "observed_frames": observed,
                "share": round(observed / span_frames, 4) if span_frames else 0.0}  # fmt: skip

    def report(self) -> dict[str, object]:
        """The ``kinlog sync --json`` document: grid, pairs, unmatched per source, details."""
        per_source = {}
        for s, src in enumerate(self.sources):
            matched = int(np.count_nonzero(self.rows[s] >= 0))
            per_source[src.name] = {
                "rows": src.rows_in, "frames": len(src.times_ns), "matched": matched,
                "body_id": src.body_id, "out_of_order": src.out_of_order,
                "unmatched": dict(src.unmatched),
            }  # fmt: skip
        return {
            "grid": {
                "frames": self.grid.frames,
                "rate_hz": round(self.grid.rate_hz, 6),
                "start_ns": self.grid.anchor_ns,
                "segments": self.grid.to_dict(),
            },
            "pairs": self.pairs(),
            "unmatched": {src.name: sum(src.unmatched.values()) for src in self.sources},
            "sources": per_source,
            "bodies": self.bodies,
        }


def grid_index(grid: Grid, times_ns: np.ndarray) -> np.ndarray:
    """Each session time's nearest grid frame within its segment (the segment whose anchor
    is the last at or before it, half a period of slack)."""
    starts = np.array(grid.segment_starts(), dtype=np.int64)
    anchors = np.array([a for _, a in grid.segments], dtype=np.int64)
    seg = np.searchsorted(anchors - grid.period_ns / 2, times_ns, side="right") - 1
    seg = np.clip(seg, 0, len(starts) - 1)
    k = starts[seg] + np.floor((times_ns - anchors[seg]) / grid.period_ns + 0.5).astype(np.int64)
    return np.clip(k, 0, max(grid.frames - 1, 0))


def plan_sync(sources: list[SourceFrames], reference: int, rate_hz: float | None,
              max_gap_s: float = MAX_GAP_S) -> SyncPlan:  # fmt: skip
    """Match every sensor's frames to the grid: nearest grid time; one frame per grid time."""
    grid = make_grid(sources, reference, rate_hz, max_gap_s)
    rows = np.full((len(sources), grid.frames), -1, dtype=np.int32)
    for s, src in enumerate(sources):
        if not len(src.times_ns):
            continue
        k = grid_index(grid, src.times_ns)
        distance = np.abs(src.times_ns - grid.times()[k])
        # Per grid frame keep the nearest of the frames that fall on it (the earlier on ties).
        order = np.lexsort((np.arange(len(k)), distance, k))
        keep = order[np.r_[True, np.diff(k[order]) != 0]]
        rows[s, k[keep]] = src.rows[keep]
        if len(keep) < len(k):
            src.unmatched[COLLISION] += len(k) - len(keep)
    return SyncPlan(grid, sources, rows)


def coverage_line(coverage: Mapping[str, Any] | None) -> str | None:
    """`SyncPlan.coverage` (as `Session.coverage` gives it) in words, as ``evaluate`` and
    ``record`` print it: "observed on 540 of the 601 frames of the mocap m span (89.9 %)";
    None when there is no span to count against."""
    if not coverage or not coverage.get("span_frames"):
        return None
    return (
        f"observed on {coverage['observed_frames']} of the {coverage['span_frames']} frames "
        f"of the {coverage['span']} span ({100 * float(coverage['share']):.1f} %)"
    )
