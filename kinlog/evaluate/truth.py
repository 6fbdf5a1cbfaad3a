"""Ground truth on the fusion grid: mocap resampled (never across a gap over 50 ms), joint maps
applied, and the optional one-shot rigid alignment."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np

from converters.skeletons import SkeletonModel
from kinlog.errors import KinlogError
from kinlog.evaluate.metrics import json_number
from kinlog.session.blocks import finite_xyz
from kinlog.session.directory import SensorView, Session
from kinlog.session.markers import MarkerMapping, apply_weights
from kinlog.session.posegraph import apply
from kinlog.session.sync import SourceFrames, source_frames

MAX_GAP_NS = 50_000_000
"""Mocap samples further apart than this are a gap: no interpolation across it (docs/design.md)."""


class Brackets(NamedTuple):
    """Where each target time falls among the sample times."""

    lo: np.ndarray
    """(n,) index of the last sample at or before the target (clipped into range)."""
    hi: np.ndarray
    """(n,) index of the first sample at or after the target (``lo`` on an exact hit)."""
    weight: np.ndarray
    """(n,) share of sample ``hi`` in the linear blend, in [0, 1)."""
    inside: np.ndarray
    """(n,) bool: both samples exist and lie at most the gap limit apart."""


def bracket(times_ns: np.ndarray, targets_ns: np.ndarray, max_gap_ns: int = MAX_GAP_NS) -> Brackets:
    """Bracket ``targets_ns`` by the ascending ``times_ns``: a target on a sample uses it alone;
    one outside the span, or between samples more than ``max_gap_ns`` apart, is not inside."""
    times = np.asarray(times_ns, dtype=np.int64)
    targets = np.asarray(targets_ns, dtype=np.int64)
    if len(times) == 0:
        zeros = np.zeros(len(targets), dtype=np.int64)
        return Brackets(zeros, zeros, np.zeros(len(targets)), np.zeros(len(targets), bool))
    lo = np.searchsorted(times, targets, side="right") - 1
    hi = np.searchsorted(times, targets, side="left")
    inside = (lo >= 0) & (hi < len(times))
    lo, hi = np.clip(lo, 0, len(times) - 1), np.clip(hi, 0, len(times) - 1)
    span = times[hi] - times[lo]
    inside &= span <= max_gap_ns
    weight = np.where(span > 0, (targets - times[lo]) / np.maximum(span, 1), 0.0)
    return Brackets(lo, hi, weight, inside)


def blend(
    weight: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    lo_present: np.ndarray,
    hi_present: np.ndarray,
) -> np.ndarray:
    """(n, J, 3) linear blend of the bracketing samples ``lo`` and ``hi`` (n, J, 3); NaN for
    a joint unless both its samples are present ((n, J) bool)."""
    w = weight[:, None, None]
    out = (1.0 - w) * lo + w * hi
    out[~(lo_present & hi_present)] = np.nan
    return out


@dataclass(frozen=True)
class MocapTruth:
    """Ground truth on demand: ``truth(times_ns)`` is (n, J, 3) in the global frame, fused joint
    order, NaN where not evaluated. Reads only the mocap rows bracketing the asked times."""

    name: str
    frames: SourceFrames
    view: SensorView  # every mocap point, into the global frame
    # (J_fused, J_mocap), ``kinlog.session.markers``: an all-zero row has no truth
    weights: np.ndarray
    fused: SkeletonModel
    max_gap_ns: int = MAX_GAP_NS
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __call__(self, times_ns: np.ndarray) -> np.ndarray:
        """True positions at ``times_ns`` (session clock), after ``transform``."""
        b = bracket(self.frames.times_ns, times_ns, self.max_gap_ns)
        n = len(b.lo)
        rows = np.where(np.concatenate([b.inside, b.inside]),
                        self.frames.rows[np.concatenate([b.lo, b.hi])], -1)  # fmt: skip
        both = self._joints(rows)  # the bracketing samples below and above, in one take
        lo, hi = both[:n], both[n:]
        truth = blend(b.weight, lo, hi, finite_xyz(lo), finite_xyz(hi))
        if (self.transform == np.eye(4)).all():  # no alignment: the product would be a copy
            return truth
        return apply(self.transform, truth)

    def _joints(self, rows: np.ndarray) -> np.ndarray:
        """(n, J_fused, 3) fused joints from the mocap ``rows`` (-1: none) by the joint map's
        weights, NaN where one of a joint's points is missing (tracking 0) in that row."""
        points, tracking = self.view.gather(rows)
        points[tracking == 0] = np.nan
        return apply_weights(self.weights, points)

    @property
    def mapped(self) -> np.ndarray:
        """(J,) bool: the fused joint has mocap points behind it."""
        return np.asarray(self.weights.any(axis=1))

    @property
    def unmapped(self) -> list[str]:
        """Fused joints without mocap points: never evaluated."""
        return [self.fused.joints[j] for j in np.flatnonzero(~self.mapped)]

    def aligned(self, matrix: np.ndarray) -> MocapTruth:
        """This truth with the rigid ``matrix`` (4x4) applied after its own transform."""
        return replace(self, transform=matrix @ self.transform)


def mocap_truth(
    session: Session, name: str | None = None, max_gap_ns: int = MAX_GAP_NS
) -> MocapTruth:
    """The session's mocap source ``name`` (default: the first) as a :class:`MocapTruth` of its
    main body (the id with the most rows), fused joints made from its points by the source's
    ``joint_map`` (``kinlog.session.markers``: same name unless mapped); a truth for
    ``kinlog.record``."""
    specs = session.manifest.mocap
    if not specs:
        raise KinlogError(
            f"session {session.manifest.name!r} has no mocap source to evaluate "
            "against (add one with session create --mocap NAME=FILE)"
        )
    spec = specs[0] if name is None else session.manifest.source(name)
    if spec.role != "mocap":
        raise KinlogError(f"source {spec.name!r} is a {spec.role}, not a mocap source")
    meta, table = session.source(spec.name)
    mapping = MarkerMapping.parse(spec.joint_map, f"mocap source {spec.name!r}")
    weights = mapping.weights(list(session.skeleton.joints), list(meta.skeleton.joints))
    view = SensorView(spec, table, np.arange(meta.skeleton.n_joints))
    frames = source_frames(spec.name, table, spec.clock_offset_ns)
    return MocapTruth(spec.name, frames, view, weights, session.skeleton, max_gap_ns)


@dataclass(frozen=True)
class Alignment:
    """The one rigid transform fitted between the mocap and a reference estimate."""

    matrix: np.ndarray
    """4x4 applied to the mocap (global frame) to bring it onto the reference estimate."""
    reference: str
    pairs: int
    residual_cm: float
    """RMS distance of the point pairs after alignment."""

    @property
    def rotation_deg(self) -> float:
        """Angle of the rotation part, degrees."""
        cos = (np.trace(self.matrix[:3, :3]) - 1.0) / 2.0
        return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report."""
        return {
            "reference": self.reference,
            "rotation_deg": json_number(self.rotation_deg),
            "translation_m": [json_number(v, 6) for v in self.matrix[:3, 3]],
            "residual_cm": json_number(self.residual_cm),
            "pairs": self.pairs,
            "matrix": self.matrix.tolist(),
        }


class RigidFit:
    """Streaming Kabsch (rotation and translation, no scale): point pairs are folded into
    their first and second moments chunk by chunk, and solved once."""

    def __init__(self) -> None:
        self.n = 0
        self.sum_src, self.sum_dst = np.zeros(3), np.zeros(3)
        self.cross = np.zeros((3, 3))  # sum of src dst^T
        self.squares = 0.0  # sum of |src|^2 + |dst|^2

    def add(self, src: np.ndarray, dst: np.ndarray) -> None:
        """Fold in the pairs (..., 3) where both points are finite."""
        ok = np.isfinite(src).all(-1) & np.isfinite(dst).all(-1)
        s, d = src[ok], dst[ok]
        self.n += len(s)
        self.sum_src += s.sum(0)
        self.sum_dst += d.sum(0)
        self.cross += s.T @ d
        self.squares += float((s * s).sum() + (d * d).sum())

    def solve(self, reference: str) -> Alignment:
        """The transform taking src onto dst in least squares, with its residual."""
        if self.n < 3:
            raise KinlogError(
                f"alignment to {reference!r}: only {self.n} joint-frames with both "
                "mocap and estimate, need at least 3"
            )
        mean_src, mean_dst = self.sum_src / self.n, self.sum_dst / self.n
        cross = self.cross - self.n * np.outer(mean_src, mean_dst)
        u, _, vt = np.linalg.svd(cross)
        d = np.sign(np.linalg.det(vt.T @ u.T))
        rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        centred = self.squares - self.n * (mean_src @ mean_src + mean_dst @ mean_dst)
        residual = max(float(centred) - 2.0 * float(np.trace(rot @ cross)), 0.0) / self.n
        matrix = np.eye(4)
        matrix[:3, :3], matrix[:3, 3] = rot, mean_dst - rot @ mean_src
        return Alignment(matrix, reference, self.n, 100.0 * math.sqrt(residual))
