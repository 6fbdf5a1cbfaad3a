"""Body association: which body of each sensor is which person, over time and across sensors.

Kinects track several bodies (NTU has two-person files; an Azure CSV can hold a second,
stationary detection) and give a body a new id after they lose it. Fusion needs one fused
body id per person. Per grid frame, each sensor's bodies are matched to the fused bodies
alive at that time by torso distance in the global frame, with an optimal assignment
(Hungarian, scipy) per sensor, gated at ``gate_m`` plus ``speed_mps`` times the time since
the fused body was last seen (a person who walked out of every view comes back elsewhere);
a body matching none starts a new fused body, and a fused body unseen for ``expire_s``
ends. Ids are stable because the match is
against each fused body's last position, not against sensor ids.

The main subject, fused by default, is the fused body with the most (sensor, frame)
observations: the person the rig was pointed at for the longest.

Association across sensors needs the sensors in one frame: before calibration (every
``to_global`` the identity, several Kinects) each sensor's bodies are associated on their
own and the main subject is each sensor's longest track, as sync did before association.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
from scipy.optimize import linear_sum_assignment

from converters.schema import positions_array, tracking_array

GATE_M = 0.5  # torso centres of one person seen by two calibrated sensors: a few cm apart
SPEED_MPS = 2.0  # how fast a person unseen for a while may have moved (a brisk walk)
EXPIRE_S = 10.0  # a person out of every view longer than this comes back as a new fused body
TORSO_CHUNK = 65536


@dataclass
class SensorRows:
    """One sensor's rows as association sees them: grid frame, body id, torso centre."""

    name: str
    frame: np.ndarray  # (rows,) grid frame index of each row
    body: np.ndarray  # (rows,) the sensor's body id
    torso: np.ndarray  # (rows, 3) torso centre in the global frame, NaN if untracked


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
    """(rows, 3) mean of the tracked torso joints of every row, in the global frame."""
    out = np.full((table.num_rows, 3), np.nan)
    for start in range(0, table.num_rows, TORSO_CHUNK):
        rows = table.slice(start, TORSO_CHUNK)
        points = positions_array(rows)[:, list(torso)].astype(np.float64)
        ok = (tracking_array(rows)[:, list(torso)] > 0) & np.isfinite(points).all(axis=2)
        with np.errstate(invalid="ignore"):
            mean = np.where(ok[..., None], points, 0).sum(1) / ok.sum(1, keepdims=True)
        out[start : start + len(mean)] = mean @ to_global[:3, :3].T + to_global[:3, 3]
    return out


def associate_each(sensors: list[SensorRows]) -> Association:
    """Uncalibrated: each sensor's longest track is fused body 0, its others 1, 2, ..."""
    labels, observations = [], Counter()
    for sensor in sensors:
        ids, counts = np.unique(sensor.body, return_counts=True)
        order = ids[np.lexsort((ids, -counts))]  # longest first
        rank = {int(b): i for i, b in enumerate(order)}
        label = np.array([rank[int(b)] for b in sensor.body], dtype=np.int64)
        labels.append(label)
        observations.update(label.tolist())
    return Association(labels, observations)


def associate(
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
