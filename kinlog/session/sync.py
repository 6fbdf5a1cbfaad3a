"""Sync: every Kinect's frames on the session clock and the reference's frame grid.

DESIGN.md's frame contract: fusion frames sit on a grid at the reference's nominal rate, so a
dropped or dead reference removes no frame; each sensor contributes its nearest frame to a
grid time (within half an interval by construction), and a group's timestamp is the grid time.

Everything here works on timestamps and row indices only (8 bytes per frame and sensor), so a
plan for an hour of five Kinects is a few MB; positions are read later, a chunk at a time.
Every input row ends up matched to a grid frame or counted under an unmatched reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

# Reasons an input row is not used, as the report spells them.
DUPLICATE = "duplicate (same timestamp and body as an earlier row)"
OTHER_BODY = "other body (not the fused subject)"
COLLISION = "another frame of this sensor was nearer the same grid time"


@dataclass
class SourceFrames:
    """One sensor's frames of the fused body, sorted on the session clock."""

    name: str
    times_ns: np.ndarray  # (F,) int64 session-clock time of each frame, ascending
    rows: np.ndarray  # (F,) int64 row of the frame in the source's table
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
    ts = table.column("timestamp_ns").to_numpy() + np.int64(clock_offset_ns)
    ids = table.column("body_id").to_numpy()
    chosen = (main_body(ids) if body is None else body) if select is None else body
    frames = SourceFrames(name, np.empty(0, np.int64), np.empty(0, np.int64), chosen, len(ts))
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
    frames.rows = mine[order][first]
    return frames


@dataclass
class Grid:
    """The fusion frame grid: ``t_k = anchor + round(k * period)`` for k in [0, frames)."""

    anchor_ns: int
    period_ns: float
    frames: int

    @property
    def rate_hz(self) -> float:
        """Grid rate, the reference's nominal rate."""
        return 1e9 / self.period_ns

    def times(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Grid times (ns) of frames [start, stop)."""
        k = np.arange(start, self.frames if stop is None else stop)
        return self.anchor_ns + np.round(k * self.period_ns).astype(np.int64)


def make_grid(sources: list[SourceFrames], reference: int, rate_hz: float | None) -> Grid:
    """A grid at the reference's rate, phased on its first frame, spanning every sensor.

    ``rate_hz`` is the reference's nominal rate (from its file's metadata); without one, the
    median interval of its frames.
    """
    ref = sources[reference].times_ns
    if rate_hz is None:
        if len(ref) < 2:
            raise ValueError("the reference has too few frames to measure its rate")
        rate_hz = 1e9 / float(np.median(np.diff(ref)))
    period = 1e9 / rate_hz
    nonempty = [s.times_ns for s in sources if len(s.times_ns)]
    if not nonempty:
        return Grid(0, period, 0)
    phase = int(ref[0]) if len(ref) else int(nonempty[0][0])
    first = min(int(t[0]) for t in nonempty)
    last = max(int(t[-1]) for t in nonempty)
    k_first = int(np.floor((first - phase) / period + 0.5))
    k_last = int(np.floor((last - phase) / period + 0.5))
    return Grid(phase + round(k_first * period), period, k_last - k_first + 1)


@dataclass
class SyncPlan:
    """Which row of each sensor feeds each grid frame (-1: none), and the accounting."""

    grid: Grid
    sources: list[SourceFrames]
    rows: np.ndarray  # (S, frames) int64 row index into each source's table, -1 if none
    times_ns: np.ndarray  # (S, frames) int64 the matched frame's session time (0 if none)
    bodies: dict[str, object] = field(default_factory=dict)  # association's summary

    def pairs(self) -> dict[str, dict[str, float | int]]:
        """Per pair of sensors, their matched frames' timestamp difference (b minus a)."""
        out: dict[str, dict[str, float | int]] = {}
        for a in range(len(self.sources)):
            for b in range(a + 1, len(self.sources)):
                both = (self.rows[a] >= 0) & (self.rows[b] >= 0)
                diff_ms = (self.times_ns[b, both] - self.times_ns[a, both]) / 1e6
                key = f"{self.sources[a].name}/{self.sources[b].name}"
                out[key] = {"matched": int(both.sum())} | (
                    {"median_ms": round(float(np.median(diff_ms)), 4),
                     "min_ms": round(float(diff_ms.min()), 4),
                     "max_ms": round(float(diff_ms.max()), 4)}
                    if both.any() else {"median_ms": None, "min_ms": None, "max_ms": None}
                )  # fmt: skip
        return out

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
            },
            "pairs": self.pairs(),
            "unmatched": {src.name: sum(src.unmatched.values()) for src in self.sources},
            "sources": per_source,
            "bodies": self.bodies,
        }


def plan_sync(sources: list[SourceFrames], reference: int, rate_hz: float | None) -> SyncPlan:
    """Match every sensor's frames to the grid: nearest grid time; one frame per grid time."""
    grid = make_grid(sources, reference, rate_hz)
    rows = np.full((len(sources), grid.frames), -1, dtype=np.int64)
    times = np.zeros((len(sources), grid.frames), dtype=np.int64)
    for s, src in enumerate(sources):
        if not len(src.times_ns):
            continue
        k = np.floor((src.times_ns - grid.anchor_ns) / grid.period_ns + 0.5).astype(np.int64)
        distance = np.abs(src.times_ns - grid.times()[k])
        # Per grid frame keep the nearest of the frames that fall on it (the earlier on ties).
        order = np.lexsort((np.arange(len(k)), distance, k))
        keep = order[np.r_[True, np.diff(k[order]) != 0]]
        rows[s, k[keep]] = src.rows[keep]
        times[s, k[keep]] = src.times_ns[keep]
        if len(keep) < len(k):
            src.unmatched[COLLISION] += len(k) - len(keep)
    return SyncPlan(grid, sources, rows, times)
