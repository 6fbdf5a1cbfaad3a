"""Per-stream and per-session quality metrics, and the flag rules over them (definitions in
``kinlog.curate``)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from converters.schema import (
    INFERRED,
    NOT_TRACKED,
    TRACKED,
    StreamMeta,
    positions_array,
    take_rows,
    tracking_array,
)
from converters.skeletons import KINECT_V2, SkeletonModel, joint_map
from kinlog.evaluate.metrics import second_difference
from kinlog.evaluate.run import evaluate
from kinlog.io.summary import GAP_FACTOR, StreamSummary
from kinlog.session.directory import Session
from kinlog.session.sync import source_frames

# -- thresholds of the flags ------------------------------------------------------------------
SHORT_S = 1.0
"""``short``: a stream under a second holds too little motion to learn from."""


LOW_TRACKING = 0.5
"""``low_tracking``: under half of the joint-rows tracked."""


MANY_GAPS = 0.05
"""``many_gaps``: over 5 % of the frames dropped."""


JITTER_MAX_MS2 = 50.0
"""``jittery`` for a Kinect at `JITTER_RATE_HZ`: real Kinect v2 and Azure streams measure
2-20 m/s^2 (../shared/data); 50 m/s^2 (5 g on the median joint) is shake or jumps, not human
motion."""


MOCAP_JITTER_MAX_MS2 = 20.0
"""``jittery`` for mocap, at `JITTER_RATE_HZ`-equivalent: optical mocap is an order of
magnitude less noisy than a Kinect, so its bar is lower before the rate scaling (the Motive
export here: 15.5 m/s^2 at 360 Hz, far under its scaled bar of 2880)."""


JITTER_RATE_HZ = 30.0
"""The rate the jitter bars are stated at. A three-point second difference turns position
noise sigma into acceleration noise sqrt(6) sigma rate^2, so the bar scales with
(rate / 30 Hz)^2: a clean 120 Hz mocap measures 16 times what it would at 30 Hz."""


MOCAP_FORMATS = frozenset({"motive_csv", "c3d", "bvh", "trc"})
"""Capture-file formats whose streams are mocap (a session says so by the source's role)."""


BONE_CV_MAX = 0.1
"""``bone_unstable``: bones stretching by over 10 % (real Kinect streams: 2.5-7 %)."""


SWAPS_MAX = 0
"""``swaps``: any left/right swap event."""


DISAGREEMENT_MAX_M = 0.10
"""``disagreement``: a sensor over 10 cm from the reference after calibration."""


MOCAP_ERROR_MAX_CM = 10.0
"""``mocap_error``: the fused skeleton over 10 cm from the mocap."""


SWAP_MARGIN_M = 0.05
"""Dead band of the lateral separation of a left/right pair (see ``swap_events``)."""


MIN_SAMPLES = 10
"""Frames (bones) or triples (jitter) a bone or joint needs to enter the median."""


MOCAP_METHOD = "default"
"""The fusion method whose error against mocap is reported."""


ERROR_WEIGHT = 10.0
"""Badness of an error row, above any count of other flags."""


@dataclass(frozen=True)
class Rule:
    """A flag raised when ``column`` is above (or below) ``threshold``; nulls never flag."""

    flag: str
    column: str
    above: bool
    threshold: float
    means: str

    def threshold_for(self, row: dict[str, Any]) -> float:
        """The threshold this row is held to (the same for every row, but see `JitterRule`)."""
        del row
        return self.threshold

    def applies(self, row: dict[str, Any]) -> bool:
        """True when the row's value breaks the rule."""
        value = row.get(self.column)
        if value is None or (isinstance(value, float) and np.isnan(value)):
            return False
        threshold = self.threshold_for(row)
        return value > threshold if self.above else value < threshold


def is_mocap(row: dict[str, Any]) -> bool:
    """Whether a report row is a mocap stream: a session source in the mocap role, or a
    capture file of a mocap format."""
    return row.get("role") == "mocap" or row.get("format") in MOCAP_FORMATS


@dataclass(frozen=True)
class JitterRule(Rule):
    """``jittery`` held to a bar per source kind (Kinect or mocap) at `JITTER_RATE_HZ`,
    scaled by the stream's (rate / 30 Hz)^2 (see `JITTER_RATE_HZ`)."""

    mocap_threshold: float = MOCAP_JITTER_MAX_MS2

    def threshold_for(self, row: dict[str, Any]) -> float:
        """The bar for this row's kind and rate (the 30 Hz bar when the rate is unknown)."""
        base = self.mocap_threshold if is_mocap(row) else self.threshold
        rate = row.get("rate_hz")
        if not isinstance(rate, (int, float)) or not np.isfinite(rate) or rate <= 0:
            return base
        return base * (float(rate) / JITTER_RATE_HZ) ** 2


RULES: tuple[Rule, ...] = (
    Rule("short", "duration_s", False, SHORT_S, f"duration under {SHORT_S:g} s"),
    Rule("low_tracking", "tracked_share", False, LOW_TRACKING,
         f"tracked share under {LOW_TRACKING:g}"),
    Rule("many_gaps", "dropped_share", True, MANY_GAPS,
         f"over {100 * MANY_GAPS:g} % of frames dropped"),
    JitterRule("jittery", "jitter_ms2", True, JITTER_MAX_MS2,
               f"jitter over {JITTER_MAX_MS2:g} m/s^2 (Kinect) or {MOCAP_JITTER_MAX_MS2:g} "
               f"(mocap) at {JITTER_RATE_HZ:g} Hz, times (rate / {JITTER_RATE_HZ:g} Hz)^2"),
    Rule("bone_unstable", "bone_cv", True, BONE_CV_MAX, f"bone-length CV over {BONE_CV_MAX:g}"),
    Rule("swaps", "swap_events", True, SWAPS_MAX, f"more than {SWAPS_MAX} left/right swaps"),
    Rule("disagreement", "disagreement_m", True, DISAGREEMENT_MAX_M,
         f"over {100 * DISAGREEMENT_MAX_M:g} cm from the reference"),
    Rule("mocap_error", "mocap_error_cm", True, MOCAP_ERROR_MAX_CM,
         f"fused error against mocap over {MOCAP_ERROR_MAX_CM:g} cm"),
)  # fmt: skip
"""The documented flag rules, in report order (``error`` and ``duplicate`` besides)."""


class MainBody(NamedTuple):
    """The main body's frames in time order: the arrays the motion metrics read."""

    times_ns: np.ndarray  # (F,)
    positions: np.ndarray  # (F, J, 3) float64
    tracked: np.ndarray  # (F, J) bool
    consecutive: np.ndarray  # (F - 1,) bool: no gap between frame k and k + 1


def main_body_frames(table: pa.Table) -> MainBody:
    """The main body's rows, sorted by time, duplicates dropped (``kinlog.session.sync``)."""
    frames = source_frames("stream", table, 0)
    taken = take_rows(table, frames.rows)
    times = frames.times_ns
    steps = np.diff(times)
    period = float(np.median(steps)) if len(steps) else 0.0
    return MainBody(
        times,
        positions_array(taken).astype(np.float64),
        tracking_array(taken) == TRACKED,
        steps <= GAP_FACTOR * period,
    )


def _median(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else None


AZURE_COMPANION = ("_orientations_3d.csv", "_positions_3d.csv")
"""An Azure Kinect orientation export and the positions file it belongs to (``NAME_
orientations_3d.csv`` beside ``NAME_positions_3d.csv``): the converter reads the pair through
the positions file, so the orientation file alone is a companion, not a failed item."""


def companion_of(path: str, paths: set[str]) -> str | None:
    """The positions file (among the corpus-relative ``paths``) an orientation CSV at
    ``path`` belongs to, or None when ``path`` is no such companion."""
    orientations, positions = AZURE_COMPANION
    if not path.lower().endswith(orientations):
        return None
    partner = path[: -len(orientations)] + positions
    return partner if partner in paths else None


def duplicated_frames(table: pa.Table) -> int:
    """Rows whose (device timestamp, body id) equals an earlier row's."""
    ts = table.column("device_timestamp_ns").to_numpy()
    ids = table.column("body_id").to_numpy()
    order = np.lexsort((ids, ts))
    same = (np.diff(ts[order]) == 0) & (np.diff(ids[order]) == 0)
    return int(np.count_nonzero(same))


def body_id_changes(table: pa.Table) -> int:
    """Times the frame's main body (its body with the most rows overall) changes between
    consecutive frames in time order."""
    ts = table.column("device_timestamp_ns").to_numpy()
    ids = table.column("body_id").to_numpy()
    if len(ids) == 0:
        return 0
    _, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
    order = np.lexsort((ids, -counts[inverse], ts))
    first = np.r_[True, np.diff(ts[order]) != 0]
    main = ids[order][first]
    return int(np.count_nonzero(np.diff(main) != 0))


def bone_cv(body: MainBody, skeleton: SkeletonModel) -> float | None:
    """Median over bones of std / mean of the length where both ends are tracked."""
    if not skeleton.bones or len(body.times_ns) == 0:
        return None
    a, b = np.array(skeleton.bones).T
    lengths = np.linalg.norm(body.positions[:, a] - body.positions[:, b], axis=-1)
    both = body.tracked[:, a] & body.tracked[:, b]
    enough = both.sum(axis=0) >= MIN_SAMPLES
    if not enough.any():
        return None
    lengths = np.where(both, lengths, np.nan)[:, enough]
    mean = np.nanmean(lengths, axis=0)
    return _median(np.nanstd(lengths, axis=0) / np.where(mean > 0, mean, np.nan))


def jitter_ms2(body: MainBody) -> float | None:
    """Median over joints of the RMS acceleration norm over tracked consecutive triples."""
    if len(body.times_ns) < 3:
        return None
    acceleration = second_difference(body.times_ns, body.positions)  # (F - 2, J, 3)
    tracked = body.tracked
    ok = tracked[:-2] & tracked[1:-1] & tracked[2:]
    ok &= (body.consecutive[:-1] & body.consecutive[1:])[:, None]
    enough = ok.sum(axis=0) >= MIN_SAMPLES
    if not enough.any():
        return None
    squares = np.where(ok, np.square(np.nan_to_num(acceleration)).sum(-1), np.nan)
    return _median(np.sqrt(np.nanmean(squares[:, enough], axis=0)))


def swap_events(body: MainBody, skeleton: SkeletonModel) -> int | None:
    """Frames where left and right labels exchange relative to the torso (module docstring):
    the torso's lateral axis reverses, or a limb pair jumps across the dead band."""
    torso = [(left, right) for left, right in skeleton.left_right if left in skeleton.torso]
    limbs = [(left, right) for left, right in skeleton.left_right if left not in skeleton.torso]
    if not torso or not limbs or len(body.times_ns) < 2:
        return None
    p, tracked, consecutive = body.positions, body.tracked, body.consecutive
    axis, torso_ok = lateral_axis(p, tracked, torso)
    both_ok = consecutive & torso_ok[1:] & torso_ok[:-1]
    reversed_axis = both_ok & (np.einsum("fk,fk->f", axis[1:], axis[:-1]) < 0)
    left, right = np.array(limbs).T
    separation = np.einsum("fpk,fk->fp", p[:, left] - p[:, right], axis)
    side = np.where(separation > SWAP_MARGIN_M, 1, np.where(separation < -SWAP_MARGIN_M, -1, 0))
    seen = tracked[:, left] & tracked[:, right]
    crossed = (side[1:] * side[:-1] == -1) & seen[1:] & seen[:-1] & both_ok[:, None]
    return int(np.count_nonzero(reversed_axis | crossed.any(axis=1)))


def lateral_axis(positions: np.ndarray, tracked: np.ndarray,
                 pairs: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(F, 3) unit axis from the torso's right to its left side: the mean of left minus
    right over the torso pairs (shoulders, hips) tracked at both ends; and (F,) whether any
    pair was (elsewhere the axis is zero)."""
    left, right = np.array(pairs).T
    both = tracked[:, left] & tracked[:, right]
    vectors = np.where(both[:, :, None], positions[:, left] - positions[:, right], 0.0)
    lateral = vectors.sum(axis=1)
    norm = np.linalg.norm(lateral, axis=1)
    ok = both.any(axis=1) & (norm > 0)
    return np.where(ok[:, None], lateral / np.where(ok, norm, 1.0)[:, None], 0.0), ok


def joint_shares(summary: StreamSummary) -> dict[str, Any]:
    """Overall tracked/inferred/missing shares, and per joint in Kinect v2 order."""
    counts = summary.state_counts.astype(np.float64)
    total = max(float(counts.sum()), 1.0)
    doc: dict[str, Any] = {
        f"{name}_share": float(counts[:, state].sum()) / total
        for name, state in (("tracked", TRACKED), ("inferred", INFERRED), ("missing", NOT_TRACKED))
    }
    try:
        to_v2 = joint_map(summary.meta.skeleton, KINECT_V2)
    except KeyError:  # a marker set: joints differ per file, no common per-joint layout
        return doc
    per_joint = counts[to_v2] / max(summary.rows, 1)
    for name, state in (("tracked", TRACKED), ("inferred", INFERRED), ("missing", NOT_TRACKED)):
        doc[f"joint_{name}"] = per_joint[:, state].tolist()
    return doc


def stream_metrics(meta: StreamMeta, table: pa.Table, summary: StreamSummary) -> dict[str, Any]:
    """Every per-stream metric of the module docstring, as report columns."""
    inspected = summary.to_dict()
    frames, dropped = int(inspected["frames"]), int(inspected["dropped_frames"])  # type: ignore[call-overload]
    body = main_body_frames(table)
    return {
        "format": meta.source_format,
        "skeleton": meta.skeleton.name,
        "rows": summary.rows,
        "frames": frames,
        "duration_s": inspected["duration_s"],
        "rate_hz": inspected["rate_hz"],
        "gaps": len(inspected["gaps"]),  # type: ignore[arg-type]
        "dropped_frames": dropped,
        "dropped_share": dropped / (frames + dropped) if frames + dropped else None,
        "duplicated_frames": duplicated_frames(table),
        "bodies": len(summary.body_ids),
        "body_id_changes": body_id_changes(table),
        **joint_shares(summary),
        "bone_cv": bone_cv(body, meta.skeleton),
        "jitter_ms2": jitter_ms2(body),
        "swap_events": swap_events(body, meta.skeleton),
    }


def summarised(meta: StreamMeta, batches: Iterator[pa.RecordBatch], schema: pa.Schema,
               name: str) -> dict[str, Any]:  # fmt: skip
    """Fold ``batches`` into a StreamSummary and a table, then measure the stream."""
    summary = StreamSummary(name, meta)
    kept = []
    for batch in batches:
        summary.add(batch)
        kept.append(batch)
    return stream_metrics(meta, pa.Table.from_batches(kept, schema), summary)


def disagreement(session: Session) -> dict[str, float | None]:
    """Per non-reference Kinect, the median distance (m) to the reference's joints on the
    grid, in the global frame, where both are tracked."""
    ref = session.reference_index
    names = [s.name for s in session.manifest.kinects]
    distances: list[list[np.ndarray]] = [[] for _ in names]
    for block in session.blocks(session.plan()):
        obs = block.observations
        tracked = (obs.tracking_state == TRACKED) & obs.valid  # (n, S, J)
        both = tracked & tracked[:, ref : ref + 1]
        apart = np.linalg.norm(obs.positions - obs.positions[:, ref : ref + 1], axis=-1)
        for s in range(len(names)):
            distances[s].append(apart[:, s][both[:, s]])
    return {name: _median(np.concatenate(distances[s])) for s, name in enumerate(names)
            if s != ref}  # fmt: skip


def mocap_error_cm(session: Session) -> float:
    """The fused MOCAP_METHOD's mean 3D error over the evaluation joints (kinlog.evaluate)."""
    return evaluate([session], [MOCAP_METHOD]).methods[MOCAP_METHOD].overall.mean_cm
