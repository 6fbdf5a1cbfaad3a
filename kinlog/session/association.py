"""Body association: which body of each sensor is which person, over time and across sensors.

Kinects track several bodies (NTU has two-person files; an Azure CSV can hold a second,
stationary detection) and give a body a new id after they lose it. Fusion needs one fused
body id per person. Association works on **tracks**, not frames: a track is one sensor's
rows of one of its body ids. A Kinect's body id is strong evidence (the SDK keeps it on
one person while it tracks them), so every row of a track gets the same fused body and the
question is only which tracks are the same person. The rules, in order:

1. **Overlap.** Two tracks of different sensors in one frame (both calibrated) that share
   at least ``MIN_SHARED`` time buckets (grid frames) are the same person when the median
   distance of their torso centres over the shared buckets is under ``gate_m`` (0.5 m; one
   person seen by two calibrated sensors: a few cm, a mirrored skeleton keeps its torso
   centre). The median ignores a sensor's bad moments (an inferred torso, a wrong depth),
   so one sensor 20 cm off for a second does not split the body. Links are taken strongest
   first (most shared buckets).
2. **Never two at once.** Two tracks of the same sensor that share buckets are two people
   (or a ghost): they never end in one fused body. Exact duplicate rows (same body id and
   timestamp) belong to their track and are counted as duplicates by sync, nothing else;
   so are rows a reader gave a new body id although they repeat another track's rows
   exactly (same bucket, same torso), as KinectReader CSV duplicates come out.
3. **Re-entry.** A group of tracks that starts after another ended (the person left every
   view, or every sensor re-identified them) continues it when its first position lies
   within ``gate_m + speed x gap`` of the other's last position extrapolated with its
   last velocity (for at most ``EXTRAPOLATE_S``), ``speed`` being the larger of
   ``speed_mps`` and 1.5 x the body's own last speed, and the gap is under ``expire_s``.
   Of several candidates the nearest wins. So a new body id is rejected whenever an
   existing body explains it; a second person appearing while the first is tracked
   elsewhere cannot be taken for them (rule 2 for the sensor that sees both, the gate for
   the others).
4. **Numbering.** Fused bodies are numbered by observations, most first: body 0 is the
   main subject (the person the rig was pointed at for the longest); ties go to the
   earlier one.

Association across sensors needs the sensors in one frame: an uncalibrated sensor (its
``to_global`` a placeholder) is a frame of its own, so its tracks only link in time
(rule 3) and its largest body is numbered 0 like the calibrated group's. With no sensor
calibrated this is "each sensor's longest track is the subject", as sync did before
association.

Cost: one vectorised pass over the rows (sort, ``np.unique``) plus pairwise work between
tracks, O(tracks^2) with tracks ~ body losses (about one a minute per sensor): an hour of
five Kinects is a few hundred tracks. No Python loop runs per frame.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from converters.schema import TRACKED, positions_array, tracking_array

GATE_M = 0.5  # torso centres of one person seen by two calibrated sensors: a few cm apart
SPEED_MPS = 2.0  # how fast a person unseen for a while may have moved (a brisk walk)
EXPIRE_S = 30.0  # a person out of every view longer than this comes back as a new fused body
EXTRAPOLATE_S = 1.0  # a lost body's last velocity is trusted this long
MIN_SHARED = 3  # buckets two tracks must share for their distance to count (rule 1, 2)
EDGE_FRAMES = 10  # frames at a track's start/end whose median is its start/end position
TORSO_CHUNK = 65536


@dataclass
class SensorRows:
    """One sensor's rows as association sees them: grid frame, body id, torso centre.

    ``group`` names the frame the sensor reports in: calibrated sensors share the global
    frame (group 0); an uncalibrated one is alone in its own."""

    name: str
    frame: np.ndarray  # (rows,) grid frame (time bucket) index of each row
    body: np.ndarray  # (rows,) the sensor's body id
    torso: np.ndarray  # (rows, 3) torso centre in the global frame, NaN if untracked
    group: int = 0


@dataclass
class Association:
    """Fused body id of every row of every sensor (-1: not associated) and the main one."""

    labels: list[np.ndarray]
    observations: Counter[int] = field(default_factory=Counter)

    @property
    def main(self) -> int | None:
        """The fused body with the most observations (ties: the lowest id)."""
        if not self.observations:
            return None
        top = max(self.observations.values())
        return min(b for b, n in self.observations.items() if n == top)

    def to_dict(self) -> dict[str, object]:
        """For reports: bodies found, their observation counts, the main subject."""
        return {
            "bodies": {int(b): n for b, n in sorted(self.observations.items())},
            "main": self.main,
        }


def torso_centres(table: pa.Table, torso: tuple[int, ...], to_global: np.ndarray) -> np.ndarray:
    """(rows, 3) mean of the torso joints of every row, in the global frame: the tracked
    ones when any is tracked (inferred joints drift), else the inferred ones; NaN when none
    is reported."""
    out = np.full((table.num_rows, 3), np.nan)
    for start in range(0, table.num_rows, TORSO_CHUNK):
        rows = table.slice(start, TORSO_CHUNK)
        points = positions_array(rows)[:, list(torso)].astype(np.float64)
        state = tracking_array(rows)[:, list(torso)]
        finite = np.isfinite(points).all(axis=2)
        tracked = (state == TRACKED) & finite
        ok = np.where(tracked.any(axis=1, keepdims=True), tracked, (state > 0) & finite)
        with np.errstate(invalid="ignore"):
            mean = np.where(ok[..., None], points, 0).sum(1) / ok.sum(1, keepdims=True)
        out[start : start + len(mean)] = mean @ to_global[:3, :3].T + to_global[:3, 3]
    return out


@dataclass
class _Track:
    """One sensor's rows of one body id, reduced to one torso centre per bucket."""

    sensor: int
    group: int
    frames: np.ndarray  # (n,) sorted unique buckets with a finite torso
    torso: np.ndarray  # (n, 3) mean torso of the track's rows in each bucket
    first: int  # first bucket of any row (finite or not)
    last: int
    rows: int  # distinct buckets of the track (duplicates once): its observations


def _tracks(sensors: list[SensorRows]) -> tuple[list[_Track], list[np.ndarray]]:
    """Every sensor's tracks and, per sensor, each row's track index (global numbering).

    A track whose every row repeats another track's row of the same sensor (same bucket,
    same torso: a reader that gave an exact duplicate row its own body id) is that track."""
    tracks: list[_Track] = []
    row_track: list[np.ndarray] = []
    for s, sensor in enumerate(sensors):
        ids, inverse = np.unique(sensor.body, return_inverse=True)
        local: list[_Track] = []
        if len(ids):
            order = np.lexsort((sensor.frame, inverse))
            bounds = np.flatnonzero(np.diff(inverse[order])) + 1
            for rows in np.split(order, bounds):
                local.append(_track(s, sensor, rows))
        alias = np.arange(len(local))
        for i, small in enumerate(local):
            for j, big in enumerate(local):
                if i != j and alias[j] == j and big.rows > small.rows and _duplicates(small, big):
                    alias[i] = j
                    break
        kept = np.flatnonzero(alias == np.arange(len(local)))
        index = np.full(len(local), -1, dtype=np.int64)
        index[kept] = np.arange(len(kept)) + len(tracks)
        row_track.append(index[alias[inverse]] if len(local) else np.zeros(0, np.int64))
        tracks += [local[k] for k in kept]
    return tracks, row_track


def _track(s: int, sensor: SensorRows, rows: np.ndarray) -> _Track:
    """The track of ``sensor``'s ``rows`` (one body id): one mean torso per bucket."""
    frames = sensor.frame[rows]
    torso = sensor.torso[rows]
    good = np.isfinite(torso).all(axis=1)
    uniq, inv = np.unique(frames[good], return_inverse=True)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inv, torso[good])
    counts = np.bincount(inv, minlength=len(uniq))[:, None]
    return _Track(s, sensor.group, uniq, sums / np.maximum(counts, 1), int(frames.min()),
                  int(frames.max()), len(np.unique(frames)))  # fmt: skip


def _duplicates(small: _Track, big: _Track) -> bool:
    """Every bucket of ``small`` is one of ``big``'s with the same torso (to 1 um)."""
    if not len(small.frames) or small.first < big.first or small.last > big.last:
        return False
    _, ia, ib = np.intersect1d(small.frames, big.frames, assume_unique=True,
                               return_indices=True)  # fmt: skip
    return len(ia) == len(small.frames) and bool(
        np.abs(small.torso[ia] - big.torso[ib]).max() < 1e-6
    )


def _shared(a: _Track, b: _Track) -> tuple[int, float]:
    """Buckets two tracks share and the median torso distance over them (inf if none)."""
    if a.first > b.last or b.first > a.last:
        return 0, np.inf
    _, ia, ib = np.intersect1d(a.frames, b.frames, assume_unique=True, return_indices=True)
    if not len(ia):
        return 0, np.inf
    return len(ia), float(np.median(np.linalg.norm(a.torso[ia] - b.torso[ib], axis=1)))


class _Clusters:
    """Union-find over tracks with the cannot-link of rule 2 (same sensor, shared time)."""

    def __init__(self, tracks: list[_Track]) -> None:
        self.tracks = tracks
        self.parent = list(range(len(tracks)))
        self.members: dict[int, list[int]] = {i: [i] for i in range(len(tracks))}

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def compatible(self, a: int, b: int) -> bool:
        """No sensor has a track in each cluster that share buckets (two bodies at once)."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        for i in self.members[ra]:
            for j in self.members[rb]:
                ti, tj = self.tracks[i], self.tracks[j]
                if ti.sensor == tj.sensor and _shared(ti, tj)[0] >= MIN_SHARED:
                    return False
        return True

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb] = ra
            self.members[ra] += self.members.pop(rb)


def _edge(tracks: list[_Track], members: list[int], end: bool) -> tuple[int, np.ndarray | None,
                                                                        np.ndarray]:  # fmt: skip
    """A cluster's first (or last) bucket, its position there (median over the tracks'
    edge frames) and, at the end, its velocity per bucket."""
    with_torso = [tracks[m] for m in members if len(tracks[m].frames)]
    velocity = np.zeros(3)
    if not with_torso:
        k = max(tracks[m].last for m in members) if end else min(tracks[m].first for m in members)
        return k, None, velocity
    frames = np.concatenate([t.frames for t in with_torso])
    torso = np.concatenate([t.torso for t in with_torso])
    k = int(frames.max() if end else frames.min())
    near = np.abs(frames - k) < EDGE_FRAMES
    position = np.median(torso[near], axis=0)
    if end:
        span = frames[near].max() - frames[near].min()
        if span > 0:
            early = frames[near] <= frames[near].min() + span / 3
            late = frames[near] >= frames[near].max() - span / 3
            dt = float(np.mean(frames[near][late]) - np.mean(frames[near][early]))
            if dt > 0:
                velocity = (np.median(torso[near][late], 0) - np.median(torso[near][early], 0)) / dt
    return k, position, velocity


def associate(
    sensors: list[SensorRows],
    period_s: float,
    gate_m: float = GATE_M,
    expire_s: float = EXPIRE_S,
    speed_mps: float = SPEED_MPS,
) -> Association:
    """Match bodies across sensors and time (the module docstring's rules); returns every
    row's fused body id."""
    tracks, row_track = _tracks(sensors)
    clusters = _Clusters(tracks)
    # Rule 1: overlap links within a frame group, strongest evidence first.
    links = []
    for i, a in enumerate(tracks):
        for j in range(i + 1, len(tracks)):
            b = tracks[j]
            if a.sensor == b.sensor or a.group != b.group:
                continue
            n, distance = _shared(a, b)
            if n >= MIN_SHARED and distance < gate_m:
                links.append((-n, distance, i, j))
    for _, _, i, j in sorted(links):
        if clusters.compatible(i, j):
            clusters.union(i, j)
    # Rule 3: re-entry. One pass over the clusters in order of their start: a cluster can
    # only continue one that started before it, whose end is kept up to date as it grows.
    expire = expire_s / period_s
    starts = {r: _edge(tracks, m, end=False) for r, m in clusters.members.items()}
    ends = {r: _edge(tracks, m, end=True) for r, m in clusters.members.items()}
    for r in sorted(starts, key=lambda r: starts[r][0]):
        start, start_pos, _ = starts[r]
        if start_pos is None:
            continue
        best, best_d = None, np.inf
        for q, (end, end_pos, velocity) in ends.items():
            gap = start - end
            if q == r or tracks[q].group != tracks[r].group or end_pos is None:
                continue
            if gap < -1 or gap > expire or starts[q][0] >= start:
                continue
            gap_s = max(gap, 0) * period_s
            speed = max(speed_mps, 1.5 * float(np.linalg.norm(velocity)) / period_s)
            ahead = end_pos + velocity * min(max(gap, 0), EXTRAPOLATE_S / period_s)
            d = float(np.linalg.norm(start_pos - ahead))
            if d < gate_m + speed * gap_s and d < best_d and clusters.compatible(q, r):
                best, best_d = q, d
        if best is not None:
            clusters.union(best, r)
            ends.pop(r)
            ends[best] = _edge(tracks, clusters.members[best], end=True)
    return _numbered(sensors, tracks, row_track, clusters)


def _numbered(
    sensors: list[SensorRows], tracks: list[_Track], row_track: list[np.ndarray],
    clusters: _Clusters,
) -> Association:  # fmt: skip
    """Rule 4: per frame group, clusters numbered by observations (most first)."""
    label_of = np.full(len(tracks), -1, dtype=np.int64)
    for group in sorted({t.group for t in tracks}):
        roots = [r for r in clusters.members if tracks[r].group == group]
        size = {r: sum(tracks[m].rows for m in clusters.members[r]) for r in roots}
        first = {r: min(tracks[m].first for m in clusters.members[r]) for r in roots}
        for rank, r in enumerate(sorted(roots, key=lambda r: (-size[r], first[r]))):
            label_of[clusters.members[r]] = rank
    labels = [label_of[rt] if len(rt) else np.zeros(0, np.int64) for rt in row_track]
    observations: Counter[int] = Counter()
    for t, label in zip(tracks, label_of.tolist(), strict=True):
        observations[label] += t.rows
    del sensors
    return Association(labels, observations)


def associate_each(sensors: list[SensorRows]) -> Association:
    """Uncalibrated: every sensor in a frame of its own (see the module docstring)."""
    return associate([SensorRows(s.name, s.frame, s.body, s.torso, i)
                      for i, s in enumerate(sensors)], 1 / 30)  # fmt: skip
