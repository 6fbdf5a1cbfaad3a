"""What ``kinlog inspect`` says about a stream: size, rate, gaps and tracking per joint.

The summary is built batch by batch (:class:`StreamSummary.add`), so it can ride along a
conversion in the same pass, and only per-frame timestamps are kept (one int64 a frame: an
hour at 30 Hz is under 1 MB).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from converters.base import ConversionReport, SkeletonReader
from converters.schema import INFERRED, NOT_TRACKED, TRACKED, StreamMeta, tracking_array

# An interval longer than this many nominal periods counts as a gap (frames were dropped).
GAP_FACTOR = 1.5


@dataclass
class StreamSummary:
    """Running totals over a stream's batches; :meth:`to_dict` gives the inspect JSON."""

    name: str
    meta: StreamMeta
    rows: int = 0
    body_ids: set[int] = field(default_factory=set)
    state_counts: np.ndarray = field(init=False)
    _timestamps: list[np.ndarray] = field(default_factory=list)
    _last_ts: int | None = None

    def __post_init__(self) -> None:
        self.state_counts = np.zeros((self.meta.skeleton.n_joints, 3), dtype=np.int64)

    def add(self, batch: pa.RecordBatch) -> None:
        """Fold one batch in; frames are the distinct device timestamps in file order."""
        self.rows += batch.num_rows
        ts = batch.column("device_timestamp_ns").to_numpy()
        keep = np.ones(len(ts), dtype=bool)
        keep[1:] = ts[1:] != ts[:-1]
        if len(ts) and self._last_ts is not None:
            keep[0] = ts[0] != self._last_ts
        self._timestamps.append(ts[keep])
        if len(ts):
            self._last_ts = int(ts[-1])
        self.body_ids.update(np.unique(batch.column("body_id").to_numpy()).tolist())
        state = tracking_array(batch)
        for s in (NOT_TRACKED, INFERRED, TRACKED):
            self.state_counts[:, s] += (state == s).sum(axis=0)

    def frame_times(self) -> np.ndarray:
        """Device timestamps (ns) of the frames, in file order."""
        return np.concatenate(self._timestamps) if self._timestamps else np.empty(0, np.int64)

    def to_dict(self, report: ConversionReport | None = None) -> dict[str, object]:
        """The inspect JSON of one source (``dropped`` comes from the conversion report)."""
        ts = self.frame_times()
        period_ns = _period_ns(ts, self.meta.rate_hz)
        gaps = _gaps(ts, period_ns)
        rows = max(self.rows, 1)
        joints = {
            name: {
                "tracked": round(float(self.state_counts[j, TRACKED]) / rows, 6),
                "inferred": round(float(self.state_counts[j, INFERRED]) / rows, 6),
                "missing": round(float(self.state_counts[j, NOT_TRACKED]) / rows, 6),
            }
            for j, name in enumerate(self.meta.skeleton.joints)
        }
        return {
            "name": self.name,
            "format": self.meta.source_format,
            "file": self.meta.source_file,
            "sha256": self.meta.source_sha256,
            "skeleton": self.meta.skeleton.name,
            "coordinates": self.meta.coordinates,
            "rows": self.rows,
            "frames": len(ts),
            "bodies": len(self.body_ids),
            "body_ids": sorted(self.body_ids),
            "rate_hz": None if period_ns is None else round(1e9 / period_ns, 3),
            "duration_s": round(float(ts[-1] - ts[0]) / 1e9, 6) if len(ts) else 0.0,
            "gaps": gaps,
            "dropped_frames": int(sum(g["missing_frames"] for g in gaps)),
            "joints": joints,
            "conversion": None if report is None else report.to_dict(),
        }


def _period_ns(ts: np.ndarray, nominal_hz: float | None) -> float | None:
    """The stream's frame period: the median interval, which drops do not move."""
    if len(ts) < 2:
        return None if nominal_hz is None else 1e9 / nominal_hz
    return float(np.median(np.diff(ts)))


def _gaps(ts: np.ndarray, period_ns: float | None) -> list[dict[str, float | int]]:
    """Intervals over GAP_FACTOR periods: where, how long, how many frames are missing."""
    if period_ns is None or len(ts) < 2:
        return []
    steps = np.diff(ts)
    where = np.flatnonzero(steps > GAP_FACTOR * period_ns)
    return [
        {
            "after_s": round(float(ts[i] - ts[0]) / 1e9, 6),
            "length_s": round(float(steps[i]) / 1e9, 6),
            "missing_frames": round(steps[i] / period_ns) - 1,
        }
        for i in where
    ]


def summarise(reader: SkeletonReader, name: str | None = None) -> StreamSummary:
    """Read an entered reader to its end and summarise it."""
    summary = StreamSummary(name or reader.path.stem, reader.meta)
    for batch in reader.batches():
        summary.add(batch)
    return summary


def inspect_json(summaries: list[tuple[StreamSummary, ConversionReport]]) -> dict[str, object]:
    """``{"sources": [...], "dropped": {reason: count}}`` over several streams."""
    dropped: dict[str, int] = {}
    for _, report in summaries:
        for reason, count in report.dropped.items():
            dropped[reason] = dropped.get(reason, 0) + count
    return {"sources": [s.to_dict(r) for s, r in summaries], "dropped": dropped}
