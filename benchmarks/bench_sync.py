"""Association and its cache: frames/s and peak memory on 1, 10 and 60-minute sessions,
against the per-frame loop it replaced (run in the same process), and what the cached labels
save record and evaluate on a simulated 10-minute session.

    python benchmarks/bench_sync.py [--minutes 1 10 60] [--session-minutes 10] [--json]

Part 1 builds association rows directly (five sensors at 30 Hz, a walker losing each sensor
about once a minute, so every sensor has many body ids and the old loop cannot take its
one-id shortcut; and the same walker with one body id per sensor throughout) and times
``associate`` and the legacy loop (copied below from commit 0e12daf) on the same rows; peak
memory is tracemalloc's peak during a second call (tracemalloc slows what it watches, so it
is off while timing), next to the int32 labels it must return.

Part 2 simulates a 10-minute walk_circle session, runs ``kinlog sync`` (which writes
``.kinlog/association.npz``), then times ``Session.association()`` cold (cache removed) and
warm, and ``kinlog evaluate`` / ``kinlog record`` with and without the cache.

Measured on the shared 2-core Intel Xeon (Python 3.11.7, load about 3): tracks 276k / 399k /
324k grid frames/s on 1 / 10 / 60 minutes (0.007 / 0.045 / 0.33 s), peak 0.2 / 0.6 / 2.6 MB
of which 0.03 / 0.34 / 2.0 MB are the labels (before, with every track a copy of its rows:
0.8 / 7.4 / 45 MB); one body id per sensor 0.2 / 1.9 / 3.3 MB, flat from about ten minutes
(windows of 16,384 frames, medians of more than 65,536 distances by counting passes). The
per-frame loop 3.2k / 4.4k / 2.3k frames/s (0.57 / 4.1 / 47 s, peak 0.8 / 8.1 MB at 1 / 10
minutes): x80-140. Association of the simulated 10-minute session costs 0.2 s cold, 0.09 s
from the cache, so the cache saves next to nothing (loaded: evaluate 32 s with it, 15 s
without; record 8.8 s with, 7.0 s without: noise). On a quiet machine (load under 1):
association 0.089 s cold, 0.018 s cached; `kinlog evaluate` 4.36 s with the cache against
4.41 s without (0.05 s saved), `kinlog record` 3.32 s against 3.40 s (0.08 s saved).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from kinlog.session.association import Association, SensorRows, associate


def synthetic_rows(minutes: float, seed: int = 0) -> list[SensorRows]:
    """Five sensors watching one walker for ``minutes``; ~1 loss per minute per sensor."""
    rng = np.random.default_rng(seed)
    frames = int(30 * 60 * minutes)
    t = np.arange(frames) / 30
    walk = np.stack([1.5 * np.sin(t / 7), 0.9 + 0.05 * np.sin(t), 2 * np.cos(t / 11)], axis=1)
    out = []
    for s in range(5):
        lost = np.zeros(frames, dtype=bool)
        for start in rng.integers(0, frames, max(1, int(minutes))):
            lost[start : start + rng.integers(15, 60)] = True
        keep = np.flatnonzero(~lost)
        ids = np.cumsum(np.r_[0, np.diff(keep) > 1]) + 1000 * s
        torso = walk[keep] + rng.normal(0, 0.02, (len(keep), 3))
        out.append(SensorRows(f"k{s}", keep, ids, torso))
    return out


# ---- the per-frame loop association replaced (kinlog commit 0e12daf), for comparison ----
GATE_M, SPEED_MPS, EXPIRE_S = 0.5, 2.0, 10.0


def legacy_associate(
    sensors: list[SensorRows],
    period_s: float,
    gate_m: float = GATE_M,
    expire_s: float = EXPIRE_S,
    speed_mps: float = SPEED_MPS,
) -> Association:
    """Match bodies across sensors and time (module docstring); returns every row's label.

    One body id per sensor over the whole session is the common case, and the answer is
    then plain: it is the subject (fused body 0), no per-frame matching needed."""
    if all(len(np.unique(s.body)) <= 1 for s in sensors):
        labels = [np.zeros(len(s.frame), dtype=np.int64) for s in sensors]
        return Association(labels, Counter({0: sum(len(s.frame) for s in sensors)}))
    labels = [np.full(len(s.frame), -1, dtype=np.int64) for s in sensors]
    expire = max(1, round(expire_s / period_s))
    which = np.concatenate([np.full(len(s.frame), i) for i, s in enumerate(sensors)])
    rows = np.concatenate([np.arange(len(s.frame)) for s in sensors])
    frames = np.concatenate([s.frame for s in sensors])
    torso = np.concatenate([s.torso for s in sensors])
    order = np.argsort(frames, kind="stable")
    bounds = np.flatnonzero(np.diff(frames[order])) + 1
    alive: dict[int, tuple[np.ndarray, int]] = {}  # fused id -> (position, last frame)
    next_id, observations = 0, Counter()
    for group in np.split(order, bounds):
        k = int(frames[group[0]])
        alive = {b: v for b, v in alive.items() if k - v[1] <= expire}
        seen: dict[int, list[np.ndarray]] = {}
        for s in np.unique(which[group]):
            cand = group[(which[group] == s) & np.isfinite(torso[group]).all(axis=1)]
            # Seen this frame already (by another sensor): fresh, the plain gate; else it
            # widens with the time the body went unseen.
            gates = {
                b: gate_m + (0.0 if b in seen else speed_mps * (k - last) * period_s)
                for b, (_, last) in alive.items()
            }
            for c, body in _match(torso[cand], alive, seen, gates):
                if body is None:
                    body, next_id = next_id, next_id + 1
                    alive[body] = (torso[cand[c]], k)
                labels[int(s)][rows[cand[c]]] = body
                seen.setdefault(body, []).append(torso[cand[c]])
        for body, points in seen.items():
            alive[body] = (np.mean(points, axis=0), k)
            observations[body] += len(points)
    _label_untracked(sensors, labels)
    return Association(labels, observations)


def _match(
    points: np.ndarray,
    alive: dict[int, tuple[np.ndarray, int]],
    seen: dict[int, list[np.ndarray]],
    gates: dict[int, float],
) -> list[tuple[int, int | None]]:
    """One sensor's bodies at one frame -> fused ids (None: new), one-to-one, each within its
    fused body's gate.

    Fused bodies already taken by this sensor's other bodies this frame cannot be reused;
    those another sensor matched this frame are compared at their fresh position."""
    if not len(points):
        return []
    ids = list(alive)
    if not ids:
        return [(c, None) for c in range(len(points))]
    where = np.array([np.mean(seen[b], axis=0) if b in seen else alive[b][0] for b in ids])
    cost = np.linalg.norm(points[:, None, :] - where[None, :, :], axis=2)
    inside = cost < np.array([gates[b] for b in ids])[None, :]
    if cost.shape == (1, 1):
        return [(0, ids[0] if inside[0, 0] else None)]
    rows, cols = linear_sum_assignment(np.where(inside, cost, 1e6))
    matched = {int(r): ids[c] for r, c in zip(rows, cols, strict=True) if inside[r, c]}
    return [(c, matched.get(c)) for c in range(len(points))]


def _label_untracked(sensors: list[SensorRows], labels: list[np.ndarray]) -> None:
    """Rows without a torso (all torso joints untracked) take the label their sensor's body
    id has elsewhere (its most common one), so a brief torso occlusion keeps the body."""
    for sensor, label in zip(sensors, labels, strict=True):
        missing = label < 0
        for body in np.unique(sensor.body[missing]):
            known = label[(sensor.body == body) & ~missing]
            if len(known):
                label[missing & (sensor.body == body)] = np.bincount(known).argmax()


def steady_rows(minutes: float, seed: int = 0) -> list[SensorRows]:
    """The same walker and sensors, each keeping one body id throughout (the common case:
    one track a sensor as long as the session)."""
    return [SensorRows(r.name, r.frame, np.full(len(r.frame), s), r.torso)
            for s, r in enumerate(synthetic_rows(minutes, seed))]  # fmt: skip


def measure(fn, rows: list[SensorRows], memory: bool = True) -> dict[str, float]:
    """Seconds and grid frames/s of one association call, and (``memory``) tracemalloc's
    peak (MB) in a second call: tracemalloc slows what it watches, so it does not run
    during the timed call."""
    frames = int(max(r.frame.max() for r in rows)) + 1
    start = time.perf_counter()
    result = fn(rows, 1 / 30)
    elapsed = time.perf_counter() - start
    main = result.observations[result.main]
    out = {"seconds": round(elapsed, 3), "frames_per_s": round(frames / elapsed),
           "bodies": len(result.observations),
           "main_share": round(main / sum(result.observations.values()), 4)}  # fmt: skip
    if memory:
        tracemalloc.start()
        fn(rows, 1 / 30)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        labels = sum(len(r.frame) for r in rows) * 4  # int32 labels, what must grow
        out |= {"peak_mb": round(peak / 2**20, 2), "labels_mb": round(labels / 2**20, 2)}
    return out


def part1(minutes: list[float], legacy_limit: float, legacy_memory_limit: float
          ) -> dict[str, object]:  # fmt: skip
    associate(synthetic_rows(0.5), 1 / 30)  # numpy's first-call allocations, not counted
    out = {}
    for m in minutes:
        rows = synthetic_rows(m)
        entry = {"rows": sum(len(r.frame) for r in rows), "new": measure(associate, rows),
                 "one_id_per_sensor": measure(associate, steady_rows(m))}  # fmt: skip
        if m <= legacy_limit:
            entry["legacy"] = measure(legacy_associate, rows, m <= legacy_memory_limit)
        out[f"{m:g} min"] = entry
    return out


def _timed(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "kinlog.cli", *args], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    return round(time.perf_counter() - start, 2)


def part2(minutes: float) -> dict[str, object]:
    from kinlog.session.directory import open_session
    from kinlog.simulate.motion import builtin_motion
    from kinlog.simulate.writer import simulate_session

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s"
        simulate_session(path, builtin_motion("walk_circle", 60 * minutes, 0), seed=0)
        cache = path / ".kinlog"
        out: dict[str, object] = {"sync_s": _timed(["sync", str(path)])}
        start = time.perf_counter()
        open_session(path).association()
        out["association_cached_s"] = round(time.perf_counter() - start, 3)
        shutil.rmtree(cache)
        start = time.perf_counter()
        open_session(path).association()
        out["association_cold_s"] = round(time.perf_counter() - start, 3)
        rrd = str(Path(tmp) / "r.rrd")
        for name, args in (("evaluate", ["evaluate", str(path)]),
                           ("record", ["record", str(path), "-o", rrd])):  # fmt: skip
            _timed(["sync", str(path)])  # the cache written again
            warm = _timed(args)
            shutil.rmtree(cache)
            cold = _timed(args)
            out[name] = {"with_cache_s": warm, "without_cache_s": cold,
                         "saved_s": round(cold - warm, 2)}  # fmt: skip
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, nargs="+", default=[1, 10, 60])
    parser.add_argument("--legacy-limit", type=float, default=60,
                        help="run the old loop only up to this many minutes")  # fmt: skip
    parser.add_argument("--legacy-memory-limit", type=float, default=10,
                        help="measure the old loop's memory up to this many minutes")  # fmt: skip
    parser.add_argument("--session-minutes", type=float, default=10)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    doc = {"association": part1(args.minutes, args.legacy_limit, args.legacy_memory_limit)}
    if args.session_minutes > 0:
        doc["cache"] = part2(args.session_minutes)
    if args.json:
        print(json.dumps(doc, indent=2))
        return
    for name, entry in doc["association"].items():
        new, old, one = entry["new"], entry.get("legacy"), entry["one_id_per_sensor"]
        line = (f"{name}: {entry['rows']} rows; tracks {new['seconds']} s "
                f"({new['frames_per_s']} frames/s, peak {new['peak_mb']} MB with "
                f"{new['labels_mb']} MB of labels, main share {new['main_share']}); one id a "
                f"sensor {one['seconds']} s, peak {one['peak_mb']} MB")  # fmt: skip
        if old:
            line += (f"; per-frame loop {old['seconds']} s ({old['frames_per_s']} frames/s, "
                     f"peak {old.get('peak_mb', '-')} MB, {old['bodies']} bodies, main share "
                     f"{old['main_share']}): x{old['seconds'] / new['seconds']:.0f}")  # fmt: skip
        print(line)
    if "cache" in doc:
        print("cache:", json.dumps(doc["cache"]))


if __name__ == "__main__":
    main()
