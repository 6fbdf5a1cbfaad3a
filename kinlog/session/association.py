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

Cost: one vectorised pass over the rows plus pairwise work between tracks, O(tracks^2)
with tracks ~ body losses (about one a minute per sensor): an hour of five Kinects is a few
hundred tracks. No Python loop runs per frame. Memory is flat in session length: rows are
read ``CHUNK`` at a time, a track is where its rows are (not a copy of them), pairs of tracks
are compared a window of ``CHUNK`` buckets at a time and a median over more than ``HELD``
distances is found by counting passes instead of holding them. What grows is the labels
(int32, 4 bytes a row) and a little per track (about 1 kB); only a body id whose rows go
back in time (rows out of order) is held whole, as sorting it needs.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator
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
CHUNK = 16384  # rows (or buckets) association works on at a time: its memory stays flat
HELD = 65536  # distances a median holds at most (more: found by counting passes)
_NO_BUCKETS = (np.zeros(0, np.int64), np.zeros((0, 3)))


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
    """Fused body id of every row of every sensor (int32; -1: not associated) and the main one."""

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
    """One sensor's rows of one body id: where they are and what association asks of them.

    Its per-bucket data (one mean torso per bucket that has a finite one) is not copied out
    of the sensor's rows: :func:`_window` reads it a window of buckets at a time, so memory
    does not grow with the track's length. Only a track whose rows go back in time (rows out
    of bucket order) holds its buckets (``held``: frames, torso), as sorting them needs."""

    sensor: int
    group: int
    rows_of: SensorRows  # the sensor's rows
    sorted_rows: bool  # the sensor's buckets never decrease row to row (windows by bisection)
    body: int  # the sensor's body id
    lo: int  # the sensor's rows [lo, hi) hold every row of the track
    hi: int
    first: int  # first bucket of any row (finite torso or not)
    last: int
    rows: int  # distinct buckets of the track (duplicates once): its observations
    finite: int  # buckets with a finite torso
    head: tuple[np.ndarray, np.ndarray] = _NO_BUCKETS  # first EDGE_FRAMES of those
    tail: tuple[np.ndarray, np.ndarray] = _NO_BUCKETS  # last EDGE_FRAMES of those
    held: tuple[np.ndarray, np.ndarray] | None = None


def _tracks(sensors: list[SensorRows]) -> tuple[list[_Track], list[tuple[np.ndarray,
                                                                         np.ndarray]]]:  # fmt: skip
    """Every sensor's tracks and, per sensor, its body ids (sorted) with each one's track
    index (global numbering): the row labels follow from a row's body id.

    A track whose every row repeats another track's row of the same sensor (same bucket,
    same torso: a reader that gave an exact duplicate row its own body id) is that track."""
    tracks: list[_Track] = []
    id_tracks: list[tuple[np.ndarray, np.ndarray]] = []
    for s, sensor in enumerate(sensors):
        local = _sensor_tracks(s, sensor)
        alias = np.arange(len(local))
        for i, small in enumerate(local):
            for j, big in enumerate(local):
                if i != j and alias[j] == j and big.rows > small.rows and _duplicates(small, big):
                    alias[i] = j
                    break
        kept = np.flatnonzero(alias == np.arange(len(local)))
        index = np.full(len(local), -1, dtype=np.int64)
        index[kept] = np.arange(len(kept)) + len(tracks)
        ids = np.array([t.body for t in local], dtype=np.int64)
        id_tracks.append((ids, index[alias]))
        tracks += [local[k] for k in kept]
    return tracks, id_tracks


class _Span:
    """What one pass over a sensor's rows learns of one body id (see :func:`_sensor_tracks`)."""

    def __init__(self, lo: int, frames: np.ndarray) -> None:
        self.lo, self.hi = lo, lo
        self.first, self.last = int(frames.min()), int(frames.max())
        self.rows = self.finite = 0
        self.ordered = True
        self.previous: int | None = None  # the last row's bucket
        self.previous_finite: int | None = None  # the last bucket with a finite torso
        self.first_finite: int | None = None

    def add(self, hi: int, frames: np.ndarray, finite: np.ndarray) -> None:
        """The id's next rows (in row order) up to row ``hi``: their buckets and which have
        a finite torso."""
        self.hi = hi
        self.first = min(self.first, int(frames.min()))
        self.last = max(self.last, int(frames.max()))
        self.ordered = self.ordered and bool((np.diff(frames) >= 0).all()) and (
            self.previous is None or frames[0] >= self.previous)  # fmt: skip
        self.rows += _new_buckets(frames, self.previous)
        self.previous = int(frames[-1])
        good = frames[finite]
        if len(good):
            self.finite += _new_buckets(good, self.previous_finite)
            self.previous_finite = int(good[-1])
            if self.first_finite is None:
                self.first_finite = int(good[0])


def _new_buckets(frames: np.ndarray, previous: int | None) -> int:
    """Distinct buckets in sorted ``frames`` that are not ``previous`` (the one before)."""
    return int((frames[1:] != frames[:-1]).sum()) + int(previous is None or frames[0] != previous)


def _sensor_tracks(s: int, sensor: SensorRows) -> list[_Track]:
    """One sensor's tracks in body id order, from one pass over its rows ``CHUNK`` at a time
    (each body id's row span, buckets, distinct and finite bucket counts), then each track's
    first and last ``EDGE_FRAMES`` buckets with a torso (:func:`_window`). A body id whose
    rows go back in time is held whole (:func:`_held`)."""
    spans: dict[int, _Span] = {}
    sorted_rows, previous = True, None
    for a in range(0, len(sensor.frame), CHUNK):
        frame, body = sensor.frame[a : a + CHUNK], sensor.body[a : a + CHUNK]
        finite = _finite(sensor.torso[a : a + CHUNK])
        sorted_rows = sorted_rows and bool((np.diff(frame) >= 0).all()) and (
            previous is None or frame[0] >= previous)  # fmt: skip
        previous = int(frame[-1])
        order = np.argsort(body, kind="stable")
        for rows in np.split(order, np.flatnonzero(np.diff(body[order])) + 1):
            key = int(body[rows[0]])
            if key not in spans:
                spans[key] = _Span(a + int(rows[0]), frame[rows])
            spans[key].add(a + int(rows[-1]) + 1, frame[rows], finite[rows])
    tracks = []
    for key in sorted(spans):
        span = spans[key]
        track = _Track(s, sensor.group, sensor, sorted_rows, key, span.lo, span.hi, span.first,
                       span.last, span.rows, span.finite)  # fmt: skip
        first, last = span.first_finite, span.previous_finite
        if not span.ordered:
            first, last = _held(track)
        if track.finite and first is not None and last is not None:
            track.head = _window(track, first, first + EDGE_FRAMES - 1)
            track.tail = _window(track, last - EDGE_FRAMES + 1, last)
        tracks.append(track)
    return tracks


def _held(track: _Track) -> tuple[int | None, int | None]:
    """Hold a track whose rows are out of bucket order: its rows sorted by bucket (then
    row), one mean torso per bucket with a finite torso (memory: the track's length).
    Returns its first and last such bucket."""
    sensor = track.rows_of
    pieces = [a + np.flatnonzero(sensor.body[a : min(a + CHUNK, track.hi)] == track.body)
              for a in range(track.lo, track.hi, CHUNK)]  # fmt: skip
    rows = np.concatenate(pieces)
    rows = rows[np.argsort(sensor.frame[rows], kind="stable")]
    track.rows = len(np.unique(sensor.frame[rows]))
    rows = rows[_finite(sensor.torso[rows])]
    frames, torso = _bucket_means(sensor.frame[rows], sensor.torso[rows])
    track.held = (frames, torso)
    track.finite = len(frames)
    return (int(frames[0]), int(frames[-1])) if len(frames) else (None, None)


def _finite(torso: np.ndarray) -> np.ndarray:
    """Rows of ``(rows, 3)`` whose three coordinates are finite (cheaper than an ``all``
    over the short axis)."""
    ok = np.isfinite(torso)
    return ok[:, 0] & ok[:, 1] & ok[:, 2]


def _bucket_means(frames: np.ndarray, torso: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows with a finite torso (sorted by bucket) -> the sorted buckets and the mean torso
    of each bucket's rows."""
    if len(frames) < 2 or (frames[1:] != frames[:-1]).all():  # one row per bucket: common
        return frames, torso
    uniq, inv = np.unique(frames, return_inverse=True)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inv, torso)
    counts = np.bincount(inv, minlength=len(uniq))[:, None]
    return uniq, sums / counts


def _window(track: _Track, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
    """The track's buckets in ``start..stop`` that have a finite torso, sorted, and the mean
    torso of each: read from the sensor's rows ``CHUNK`` at a time (only the rows of those
    buckets when the sensor's rows are in bucket order), or from ``held``."""
    if track.held is not None:
        frames, torso = track.held
        i, j = np.searchsorted(frames, [start, stop + 1])
        return frames[i:j], torso[i:j]
    sensor = track.rows_of
    lo, hi = track.lo, track.hi
    if track.sorted_rows:  # the rows of buckets start..stop are one run of rows
        bounds = np.searchsorted(sensor.frame, [start, stop + 1])
        lo, hi = max(lo, int(bounds[0])), min(hi, int(bounds[1]))
    parts_f, parts_x = [], []
    for a in range(lo, hi, CHUNK):
        b = min(a + CHUNK, hi)
        frame, torso = sensor.frame[a:b], sensor.torso[a:b]
        take = (sensor.body[a:b] == track.body) & _finite(torso)
        if not track.sorted_rows:
            take &= (frame >= start) & (frame <= stop)
        if take.all():
            parts_f.append(frame)
            parts_x.append(torso)
        else:
            parts_f.append(frame[take])
            parts_x.append(torso[take])
    if not parts_f:
        return _NO_BUCKETS
    if len(parts_f) == 1:
        return _bucket_means(parts_f[0], parts_x[0])
    return _bucket_means(np.concatenate(parts_f), np.concatenate(parts_x))


def _common(fa: np.ndarray, fb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices into two sorted arrays of distinct buckets of the buckets they share."""
    at = np.searchsorted(fb, fa)
    inside = np.flatnonzero(at < len(fb))
    ia = inside[fb[at[inside]] == fa[inside]]
    return ia, at[ia]


def _shared_windows(a: _Track, b: _Track) -> Iterator[tuple[np.ndarray, np.ndarray,
                                                            np.ndarray, np.ndarray]]:  # fmt: skip
    """For the buckets both tracks hold (with a finite torso), ``CHUNK`` buckets at a time:
    ``(a's torso, b's torso)`` at them, and the windows' own buckets for checks."""
    start, stop = max(a.first, b.first), min(a.last, b.last)
    for w in range(start, stop + 1, CHUNK):
        end = min(w + CHUNK - 1, stop)
        fa, xa = _window(a, w, end)
        fb, xb = _window(b, w, end)
        ia, ib = _common(fa, fb)
        yield xa[ia], xb[ib], fa, fb


def _shared_count(a: _Track, b: _Track, enough: int) -> int:
    """Buckets two tracks share (counting stops at ``enough``)."""
    if a.first > b.last or b.first > a.last or not (a.finite and b.finite):
        return 0
    n = 0
    for xa, _, _, _ in _shared_windows(a, b):
        n += len(xa)
        if n >= enough:
            break
    return n


def _duplicates(small: _Track, big: _Track) -> bool:
    """Every bucket of ``small`` is one of ``big``'s with the same torso (to 1 um)."""
    if not small.finite or small.first < big.first or small.last > big.last:
        return False
    for xs, xb, fs, _ in _shared_windows(small, big):
        if len(xs) != len(fs) or (len(xs) and np.abs(xs - xb).max() >= 1e-6):
            return False
    return True


def _shared(a: _Track, b: _Track) -> tuple[int, float]:
    """Buckets two tracks share and the median torso distance over them (inf if none)."""
    if a.first > b.last or b.first > a.last or not (a.finite and b.finite):
        return 0, np.inf

    def distances() -> Iterator[np.ndarray]:
        for xa, xb, _, _ in _shared_windows(a, b):
            yield np.linalg.norm(xa - xb, axis=1)

    return _median(distances)


def _top_digit(values: np.ndarray, shift: int = 48) -> np.ndarray:
    """16 bits of the bit patterns of non-negative doubles from bit ``shift`` (48: the top
    ones, sign and exponent first): the bit patterns order such doubles as their values."""
    bits = np.ascontiguousarray(values, dtype=np.float64).view(np.uint64)
    return ((bits >> np.uint64(shift)) & np.uint64(0xFFFF)).astype(np.intp)


def _median(values: Callable[[], Iterator[np.ndarray]]) -> tuple[int, float]:
    """How many non-negative doubles ``values()`` yields (chunk by chunk) and their median,
    exactly as ``np.median`` gives it, holding at most ``HELD`` of them: a first pass counts
    them (and, past ``HELD``, counts their top 16 bits instead of holding them); the middle
    ones are then found by :func:`_kth_smallest`, usually in one more pass. (0, inf) for
    none."""
    n, held, top = 0, [], None
    for chunk in values():
        n += len(chunk)
        if top is not None:
            top += np.bincount(_top_digit(chunk), minlength=1 << 16)
            continue
        held.append(chunk)
        if n > HELD:  # too many to hold: count their top bits instead
            top = np.zeros(1 << 16, dtype=np.int64)
            for part in held:
                top += np.bincount(_top_digit(part), minlength=1 << 16)
            held = []
    if not n:
        return 0, np.inf
    if top is None:
        return n, float(np.median(np.concatenate(held)))
    low, high = (_kth_smallest(values, k, top) for k in ((n - 1) // 2, n // 2))
    return n, (low + high) / 2 if n % 2 == 0 else low


def _kth_smallest(values: Callable[[], Iterator[np.ndarray]], k: int, top: np.ndarray) -> float:
    """The ``k``-th smallest (from 0) of the non-negative doubles ``values()`` yields, given
    the counts of their top 16 bits (``top``): the bit patterns of those with the k-th's
    leading bits are narrowed 16 bits a pass until at most ``HELD`` remain, which one more
    pass gathers and partitions."""
    counts, prefix, mask = top, 0, 0
    for shift in (48, 32, 16, 0):
        below = np.cumsum(counts)
        digit = int(np.searchsorted(below, k, side="right"))
        k -= int(below[digit - 1]) if digit else 0
        prefix |= digit << shift
        mask |= 0xFFFF << shift
        if int(counts[digit]) <= HELD or shift == 0:
            break
        counts = np.zeros(1 << 16, dtype=np.int64)
        for chunk in values():
            mine = chunk[_matches(chunk, prefix, mask)]
            counts += np.bincount(_top_digit(mine, shift - 16), minlength=1 << 16)
    if mask == (1 << 64) - 1:  # every bit known
        return float(np.array([prefix], dtype=np.uint64).view(np.float64)[0])
    kept = np.concatenate([chunk[_matches(chunk, prefix, mask)] for chunk in values()])
    return float(np.partition(kept, k)[k])


def _matches(values: np.ndarray, prefix: int, mask: int) -> np.ndarray:
    """Which non-negative doubles have the bits ``prefix`` under ``mask``."""
    bits = np.ascontiguousarray(values, dtype=np.float64).view(np.uint64)
    return np.asarray((bits & np.uint64(mask)) == np.uint64(prefix))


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
                if ti.sensor == tj.sensor and _shared_count(ti, tj, MIN_SHARED) >= MIN_SHARED:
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
    edge frames) and, at the end, its velocity per bucket.

    Only the tracks' first (last) ``EDGE_FRAMES`` buckets with a torso can lie within
    ``EDGE_FRAMES`` of the cluster's edge (buckets are distinct whole numbers), so those are
    all it reads."""
    with_torso = [tracks[m] for m in members if tracks[m].finite]
    velocity = np.zeros(3)
    if not with_torso:
        k = max(tracks[m].last for m in members) if end else min(tracks[m].first for m in members)
        return k, None, velocity
    frames = np.concatenate([(t.tail if end else t.head)[0] for t in with_torso])
    torso = np.concatenate([(t.tail if end else t.head)[1] for t in with_torso])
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
    tracks, id_tracks = _tracks(sensors)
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
    return _numbered(sensors, tracks, id_tracks, clusters)


def _numbered(
    sensors: list[SensorRows], tracks: list[_Track],
    id_tracks: list[tuple[np.ndarray, np.ndarray]], clusters: _Clusters,
) -> Association:  # fmt: skip
    """Rule 4: per frame group, clusters numbered by observations (most first). A row's
    label is its body id's track's, looked up ``CHUNK`` rows at a time into int32 labels
    (the only output that grows with the session)."""
    label_of = np.full(len(tracks), -1, dtype=np.int64)
    for group in sorted({t.group for t in tracks}):
        roots = [r for r in clusters.members if tracks[r].group == group]
        size = {r: sum(tracks[m].rows for m in clusters.members[r]) for r in roots}
        first = {r: min(tracks[m].first for m in clusters.members[r]) for r in roots}
        for rank, r in enumerate(sorted(roots, key=lambda r: (-size[r], first[r]))):
            label_of[clusters.members[r]] = rank
    labels = []
    for sensor, (ids, index) in zip(sensors, id_tracks, strict=True):
        of_id = label_of[index].astype(np.int32)
        out = np.empty(len(sensor.body), dtype=np.int32)
        for a in range(0, len(out), CHUNK):
            out[a : a + CHUNK] = of_id[np.searchsorted(ids, sensor.body[a : a + CHUNK])]
        labels.append(out)
    observations: Counter[int] = Counter()
    for t, label in zip(tracks, label_of.tolist(), strict=True):
        observations[label] += t.rows
    return Association(labels, observations)
