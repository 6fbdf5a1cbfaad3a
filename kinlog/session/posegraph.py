"""One joint least-squares refinement of every sensor's pose over all pairs' correspondences.

Pairwise calibration fits sensor ``b`` onto sensor ``a`` from the joints both track at the
same moments; a sensor side-on to the reference shares few well-tracked frames with it but
many with its neighbour. The pairs form a graph; after a spanning tree gives every sensor a
first pose (its fit composed along the tree), this module refines all poses at once:

    minimise  sum over links (a, b), over their correspondences (p_b, p_a), weights w:
              w ||T_a p_a - T_b p_b||^2          with the fixed sensors' T held

by block coordinate descent: each free sensor in turn gets the rigid fit (Kabsch) of its
points onto its partners' points as the partners' current poses place them. Every step
solves its block exactly, so the sum never increases; on a tree it is exact after one
sweep, with extra links it converges in a few dozen.

`bootstrap` measures how well the data pin each pose: resample every link's frames with
replacement (as weights), refine again from the solution, and take the 95th percentile of
each pose's rotation and translation difference.

Arrays in, arrays out: no session, no file I/O.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Link:
    """Correspondences between sensors ``a`` and ``b``: ``dst`` (P, 3) in a's frame,
    ``src`` (P, 3) the same physical points in b's frame, ``frame`` (P,) the frame each
    came from (what the bootstrap resamples)."""

    a: int
    b: int
    src: np.ndarray
    dst: np.ndarray
    frame: np.ndarray


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform (no scale) minimising ||T src - dst||^2 over (n, 3) points."""
    mean_src, mean_dst = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - mean_src).T @ (dst - mean_dst))
    flip = np.sign(np.linalg.det(vt.T @ u.T))  # a reflection is not a pose
    rotation = vt.T @ np.diag([1.0, 1.0, flip]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, mean_dst - rotation @ mean_src
    return out


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``transform`` (4x4) applied to points (..., 3)."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def weighted_kabsch(src: np.ndarray, dst: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform minimising sum w ||T src - dst||^2 over (n, 3) points."""
    total = max(float(weight.sum()), 1e-12)
    mean_src = weight @ src / total
    mean_dst = weight @ dst / total
    u, _, vt = np.linalg.svd(((src - mean_src) * weight[:, None]).T @ (dst - mean_dst))
    flip = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, flip]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, mean_dst - rotation @ mean_src
    return out


def _change(a: np.ndarray, b: np.ndarray) -> float:
    """A scale-free size of the difference of two poses: rotation (rad) + translation (m)."""
    cos = np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.arccos(cos) + np.linalg.norm(a[:3, 3] - b[:3, 3]))


@dataclass(frozen=True)
class _Moments:
    """A link's weighted sums: all a rigid fit needs, whatever the partner's pose (the
    targets are linear in it), so a refinement step costs the same for 10 or 10^6 points."""

    weight: float
    src: np.ndarray  # sum w src (3,)
    dst: np.ndarray  # sum w dst (3,)
    cross: np.ndarray  # sum w src dst^T (3, 3)

    @classmethod
    def of(cls, link: Link, weight: np.ndarray) -> _Moments:
        return cls(float(weight.sum()), weight @ link.src, weight @ link.dst,
                   (link.src * weight[:, None]).T @ link.dst)  # fmt: skip


def fit_moments(total: float, x: np.ndarray, y: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The rigid fit from sums (weight, sum w x, sum w y, sum w x y^T) of point pairs."""
    mean_x, mean_y = x / max(total, 1e-12), y / max(total, 1e-12)
    u, _, vt = np.linalg.svd(xy - total * np.outer(mean_x, mean_y))
    flip = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, flip]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, mean_y - rotation @ mean_x
    return out


def refine(
    poses: dict[int, np.ndarray],
    links: list[Link],
    fixed: Iterable[int],
    weights: list[np.ndarray] | None = None,
    iterations: int = 200,
    tolerance: float = 1e-10,
) -> dict[int, np.ndarray]:
    """Poses (sensor -> 4x4 to the common frame) refined over ``links`` (module
    docstring), ``fixed`` sensors held; ``poses`` is the start and must place every sensor
    of every link. ``weights``: per link, per correspondence (default 1)."""
    fixed = set(fixed)
    out = {s: p.copy() for s, p in poses.items()}
    weights = weights or [np.ones(len(link.src)) for link in links]
    moments = [_Moments.of(link, w) for link, w in zip(links, weights, strict=True)]
    free = [s for s in out if s not in fixed and any(s in (k.a, k.b) for k in links)]
    for _ in range(iterations):
        largest = 0.0
        for sensor in free:
            total, x, y, xy = 0.0, np.zeros(3), np.zeros(3), np.zeros((3, 3))
            for link, m in zip(links, moments, strict=True):
                if link.b == sensor:  # own points src, targets T_a dst
                    rotation, shift = out[link.a][:3, :3], out[link.a][:3, 3]
                    own, other, cross = m.src, m.dst, m.cross
                elif link.a == sensor:  # own points dst, targets T_b src
                    rotation, shift = out[link.b][:3, :3], out[link.b][:3, 3]
                    own, other, cross = m.dst, m.src, m.cross.T
                else:
                    continue
                total += m.weight
                x += own
                y += rotation @ other + m.weight * shift
                xy += cross @ rotation.T + np.outer(own, shift)
            new = fit_moments(total, x, y, xy)
            largest = max(largest, _change(out[sensor], new))
            out[sensor] = new
        if largest < tolerance:
            break
    return out


def residuals(poses: dict[int, np.ndarray], link: Link) -> np.ndarray:
    """(P,) distance between a link's correspondences once both are placed by ``poses``."""
    return np.linalg.norm(apply(poses[link.a], link.dst) - apply(poses[link.b], link.src),
                          axis=1)  # fmt: skip


def bootstrap(
    poses: dict[int, np.ndarray],
    links: list[Link],
    fixed: Iterable[int],
    resamples: int,
    seed: int,
    iterations: int = 20,
) -> dict[int, tuple[float, float]]:
    """Per free sensor, the 95th percentile over ``resamples`` of (rotation degrees,
    translation metres) between ``poses`` and the refinement of frame-resampled links."""
    fixed = set(fixed)
    rng = np.random.default_rng(seed)
    free = [s for s in poses if s not in fixed and any(s in (k.a, k.b) for k in links)]
    angles: dict[int, list[float]] = {s: [] for s in free}
    shifts: dict[int, list[float]] = {s: [] for s in free}
    codes = [np.unique(link.frame, return_inverse=True) for link in links]
    for _ in range(resamples):
        weights = []
        for frames, inverse in codes:
            counts = np.bincount(rng.integers(0, len(frames), len(frames)), minlength=len(frames))
            weights.append(counts[inverse].astype(np.float64))
        again = refine(poses, links, fixed, weights, iterations)
        for s in free:
            cos = np.clip((np.trace(poses[s][:3, :3].T @ again[s][:3, :3]) - 1) / 2, -1.0, 1.0)
            angles[s].append(float(np.degrees(np.arccos(cos))))
            shifts[s].append(float(np.linalg.norm(poses[s][:3, 3] - again[s][:3, 3])))
    return {
        s: (float(np.percentile(angles[s], 95)) if angles[s] else 0.0,
            float(np.percentile(shifts[s], 95)) if shifts[s] else 0.0)
        for s in free
    }  # fmt: skip
