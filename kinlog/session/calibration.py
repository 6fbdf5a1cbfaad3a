"""Extrinsics from the people in the scene: each Kinect's rigid transform to the reference.

Most recordings have no checkerboard calibration (the real dual Azure set has none), but
every frame in which two sensors track the same body gives point correspondences: the same
joints seen in two camera frames, *when the frames are paired at the same moment*. Pose and
clock offset are coupled, so calibration finds them together, for every pair of sensors:

1. **shift** (``kinlog.session.spacetime``): every shift of the second sensor's clock within
   ``max_clock_offset_s`` of the manifest's pairing is scored by how well one rigid
   transform explains the paired skeletons (a truncated joint cost, mirror-aware); the best
   local minima are the candidates, with the manifest's own pairing;
2. **fit** at each candidate: pair the frames, keep joints both report as *tracked*; RANSAC
   over frames (a one-frame Kabsch fit on the torso joints scored by how many frames it
   explains within ``inlier_m``); leave out frames where the two skeletons, once
   transformed, face opposite ways (a Kinect that sees the back mirrors the limbs); least
   squares over the inlier frames (on Kinect v2 over every joint both track, on Azure over
   the torso: `CalibrationConfig.all_joints`), twice, dropping joints over ``3 x`` the median
   residual the second time; the fit's cost is the truncated cost of all paired frames;
3. **choose**: the cheapest candidate, then the cheapest of the frames within
   ``FINE_SLOTS`` of it (each refitted), and the sub-frame offset that makes paired frames
   coincide; a block bootstrap of that frame choice measures how far a frame's doubt moves
   the pose (``shift_*_spread``). Another candidate about as cheap (``AMBIGUOUS_RATIO``)
   with a pose over ``AMBIGUOUS_DEG`` apart makes the pair **ambiguous**: a uniform spin or
   a circle at constant speed turns a time shift into a rotation about its axis, and no
   data can tell them apart;
4. **evidence** per pair: at least ``min_frames`` *inlier* frames (not merely paired ones:
   one inlier frame of 13 once gave a fit 155 degrees off with a plausible 3.7 cm
   residual), ``min_inlier_share`` of the paired, unmirrored frames agreeing, a median
   residual under ``max_residual_m``, not where the other sensor stands; a pair meeting
   these *supports* the graph, and *carries* a sensor when its bootstrap over the inlier
   frames also stays under ``max_rotation_spread_deg`` and ``max_translation_spread_m``;
5. **graph** (``kinlog.session.posegraph``): every sensor gets a first pose and clock
   offset along the tree of supporting pairs from the reference that accumulates the least
   bootstrap variance (a side-on sensor shares more with its neighbour than with the
   reference), then ONE joint least-squares refinement of all poses over the
   correspondences of every supporting pair whose shift agrees with the tree's offsets;
6. **quality bar** per sensor on the refined pose: a bootstrap of the whole refinement
   (frames resampled in every pair) under the spread limits, and so the clock-shift spreads
   of the pairs on its path (added in quadrature), the median residual of its
   pairs under ``max_residual_m``, not co-located with the reference. The quality record
   (inlier frames, residual, bootstrap spreads, the frames' spatial spread, the pairs
   used) goes into the manifest whether the fit passed or was refused.

One sensor failing does not abort the others: it is marked ``refused`` with its reason
(identity kept, ``transform_source = "refused"``), left out of fusion, and listed. A
calibrated sensor whose clock shift moved its frames to other moments gets the new clock
offset (``clock_offset_was_ns`` records the old one).

**Existing extrinsics are kept:** a sensor whose ``to_global`` came from a calibration or
was given (``transform_source`` ``calibration`` / ``given``; identity placeholders do not
count) keeps it unless ``force``; the new fit is still computed and its distance from the
kept one reported.

The result goes into the manifest's ``to_global`` with residuals per sensor and per joint.
"""

from __future__ import annotations

import heapq
import tomllib
from dataclasses import dataclass, field, replace
from itertools import combinations
from typing import TYPE_CHECKING

import numpy as np

from converters.schema import TRACKED
from converters.skeletons import SkeletonModel
from kinlog.errors import KinlogError
from kinlog.session.posegraph import (
    Link,
    apply,
    bootstrap,
    fit_moments,
    kabsch,
    refine,
    residuals,
)
from kinlog.session.spacetime import ShiftScan, candidate_shifts, scan_shifts, truncated_cost
from kinlog.session.sync import SAFE_NS

if TYPE_CHECKING:
    from kinlog.session.directory import SensorView, Session
    from kinlog.session.sync import SyncPlan

# The joints that calibrate: the torso (spine, neck, shoulders, hips, clavicles). Limbs and
# faces move fast and are tracked less consistently between views: fitting them too biases
# the transform (on the real dual Azure set: 2.2 cm median residual with every joint,
# 1.1 cm with these). Other skeletons calibrate on every joint.
CALIBRATION_JOINTS: dict[str, tuple[str, ...]] = {
    "kinect_v2": (
        "SpineBase",
        "SpineMid",
        "SpineShoulder",
        "Neck",
        "ShoulderLeft",
        "ShoulderRight",
        "HipLeft",
        "HipRight",
    ),
    "azure_kinect": (
        "PELVIS",
        "SPINE_NAVEL",
        "SPINE_CHEST",
        "NECK",
        "CLAVICLE_LEFT",
        "CLAVICLE_RIGHT",
        "SHOULDER_LEFT",
        "SHOULDER_RIGHT",
        "HIP_LEFT",
        "HIP_RIGHT",
    ),
}

# A candidate shift whose fit costs at most this many times the best one's, with a pose this
# far apart, makes a pair ambiguous; candidates closer than SEPARATION_NS are one shift. The
# margin is wide because two shifts pair different stretches of the recording, whose costs
# differ by a few % anyway: on simulated spins a wrong alias cost 5 % less than the truth.
AMBIGUOUS_RATIO = 1.15
AMBIGUOUS_DEG = 5.0
SEPARATION_NS = 500_000_000
# Slots (frames) either side of the chosen shift refitted and compared (the scan's one-frame
# hypotheses resolve a slow motion's shift to a slot or two).
FINE_SLOTS = 3
# Frames per block of the bootstrap over the clock shift's slot (frames a second apart are
# not independent: a block of a second is).
BLOCK_FRAMES = 30
# Correspondences per pair kept for the joint refinement (frames spread evenly).
REFINE_FRAMES = 1500
# Scan candidates costing more than this times the best one's are not fitted in full.
SCAN_PRUNE = 1.5
# The shift scan reads the frames within this of the reference's middle (plus the prior on
# the clocks): a long session's scan costs as much as a ten-minute one's.
SCAN_HALF_WINDOW_S = 300.0

# Skeletons whose final fit uses every joint both sensors track (CalibrationConfig.all_joints).
REFINE_ON_EVERY_JOINT = ("kinect_v2",)

# RANSAC scores each hypothesis on this many frames (spread evenly), and the best
# RANSAC_FINAL of them on RANSAC_SCORE_FRAMES.
RANSAC_SAMPLE = 150
RANSAC_FINAL = 8
RANSAC_SCORE_FRAMES = 1000
# Added to a frame's cost with left and right exchanged: breaks the tie of a symmetric pose
# in favour of the labels as reported (the common case), far under a limb's disagreement.
MIRROR_PENALTY = 0.01

# Paired frames used per pair, spread evenly over the session: a rigid fit needs far fewer
# (a minute of frames), and this bounds memory and time for hour-long captures.
MAX_FRAMES = 2000


@dataclass(frozen=True)
class CalibrationConfig:
    """The constants of skeleton calibration, with why they have their defaults."""

    inlier_m: float = 0.05
    """A frame agrees with a hypothesis when its median joint residual is under this: 5 cm,
    about twice the Kinect's joint noise, well under a mirrored limb's error (~30 cm)."""
    hypotheses: int = 200
    """RANSAC hypotheses (one frame each): with 30 % bad frames, 200 draws miss a good frame
    with probability 0.3^200."""
    min_joints: int = 5
    """Least calibration joints both sensors track in a frame for it to count: fewer fit
    poorly (the torso set has 8 to 10)."""
    min_frames: int = 8
    """Least *inlier* frames (agreeing with the fit) for a usable fit: a quarter of a second,
    so one lucky frame cannot carry a transform, and enough distinct frames for the
    bootstrap to measure something. The bootstrap spreads, not this count, judge whether
    the frames pin the fit down: a 0.6 s sprint seen by two Kinects gives 10 to 18 paired
    frames and a fit within 1 degree and 4 cm (it was 30, a second, which refused every
    sensor of that clip)."""
    max_residual_m: float = 0.06
    """Largest median joint residual of an accepted fit (Kinect noise plus bias: 1-3 cm)."""
    bootstrap: int = 30
    """Resamples of the inlier frames that measure how well the data pin the fit."""
    max_rotation_spread_deg: float = 1.0
    """Largest 95th-percentile bootstrap rotation difference of an accepted fit."""
    max_translation_spread_m: float = 0.04
    """Largest 95th-percentile bootstrap translation difference of an accepted fit."""
    max_clock_offset_s: float | None = 120.0
    """Prior on the clocks: the scan tries shifts of each sensor's clock within this of the
    manifest's pairing (``None``: every shift that leaves half the frames paired). PCs set
    by hand or by NTP agree within a minute or two; further apart, run ``kinlog sync
    --estimate-offsets`` first (its speed correlation spans the whole recording) or raise
    this. It bounds the scan's cost on long sessions: ``2 x this x rate`` shifts a pair."""
    shift_candidates: int = 4
    """Best local minima of the shift scan fitted in full (periodic motions have aliases)."""
    colocated_deg: float = 10.0
    colocated_m: float = 0.3
    """A fit within ``colocated_deg`` and ``colocated_m`` of the identity is refused: two
    Kinects do not stand in one place looking one way, but a subject spinning at the
    rig's centre seen with a clock offset a fraction of a turn wrong fits that way."""
    all_joints: bool = True
    """Final least squares over every joint both sensors track (limbs lengthen the lever
    arm of the rotation), not only the torso joints RANSAC and the mirror test use; for the
    skeletons in ``REFINE_ON_EVERY_JOINT``. On simulated Kinect v2 sessions this takes the
    facing sensors from 3 degrees / 15 cm off to under 1.5 degrees / 6 cm; on the real dual
    Azure set the torso alone fits at 1.05 cm against 2.2 cm for every joint (k4abt's limbs
    disagree between views), so Azure keeps the torso."""
    min_inlier_share: float = 0.25
    """Least share of the paired frames that must agree with the fit: a
    wrong clock offset pairs frames of different moments, and a fit explaining a tenth of
    them is a coincidence."""
    seed: int = 0


@dataclass(frozen=True)
class Calibration:
    """One sensor's transform to the reference (or to the other sensor of a pair) and how
    well it fits."""

    to_reference: np.ndarray  # 4x4: sensor frame -> reference frame
    median_residual_m: float
    inliers: int  # frames used in the final fit
    frames: int  # frames paired with the reference
    mirrored: int  # inlier frames taken with left and right exchanged (seen from behind)
    per_joint_m: dict[str, float]
    quality: dict[str, float] = field(default_factory=dict)
    """Bootstrap spreads and the frames' spatial spread (see the module docstring)."""
    via: str = ""
    """The sensor the fit was made against (the reference, or a calibrated neighbour)."""
    links: tuple[str, ...] = ()
    """The sensors whose pairs with this one the joint refinement used."""
    cost: float = float("nan")
    """Truncated pose cost of the fit over its paired frames (lower is better; compares the
    clock shifts of one pair)."""
    shift_ns: int = 0
    """The shift of this sensor's clock (relative to the manifest's) the fit pairs at."""
    points: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(
        default=None, repr=False, compare=False
    )
    """The fit's correspondences: this sensor's points, the other's, their frames."""

    @property
    def rotation_deg(self) -> float:
        """Angle of the rotation, degrees."""
        return rotation_angle_deg(self.to_reference[:3, :3])

    def to_dict(self) -> dict[str, object]:
        """The ``calibrate --json`` entry of this sensor."""
        return {
            "median_residual_m": round(self.median_residual_m, 5),
            "inliers": self.inliers,
            "frames": self.frames,
            "mirrored_frames": self.mirrored,
            "rotation_deg": round(self.rotation_deg, 4),
            "translation_m": [round(float(v), 5) for v in self.to_reference[:3, 3]],
            "per_joint_residual_m": {k: round(v, 5) for k, v in self.per_joint_m.items()},
            **{k: round(v, 5) for k, v in self.quality.items()},
            **({"via": self.via} if self.via else {}),
            **({"links": list(self.links)} if self.links else {}),
        }

    def refusal(self, config: CalibrationConfig) -> str | None:
        """Why this fit is below the quality bar (module docstring, steps 4 and 6), or None."""
        return self.weakness(config) or self.spread_refusal(config)

    def weakness(self, config: CalibrationConfig) -> str | None:
        """Why this fit is no evidence at all (too few agreeing frames, too large a residual,
        co-located), or None: then it supports the graph even if not pinned down."""
        if self.inliers < config.min_frames:
            return (f"only {self.inliers} inlier frames of {self.frames} paired "
                    f"(need {config.min_frames})")  # fmt: skip
        if self.inliers < config.min_inlier_share * max(self.frames, 1):
            share = f"{100 * config.min_inlier_share:.0f} %"
            return (f"only {self.inliers} of {self.frames} paired frames agree with the fit "
                    f"(need {share}: clock offset wrong?)")  # fmt: skip
        if not self.median_residual_m <= config.max_residual_m:
            return (f"median residual {100 * self.median_residual_m:.1f} cm over "
                    f"{100 * config.max_residual_m:.0f} cm")  # fmt: skip
        if (rotation_angle_deg(self.to_reference[:3, :3]) < config.colocated_deg
                and np.linalg.norm(self.to_reference[:3, 3]) < config.colocated_m):  # fmt: skip
            return ("the fit puts the sensor where the other one stands, looking the same "
                    "way: a subject turning in place with a wrong clock offset looks like "
                    "that from every sensor")  # fmt: skip
        return None

    def spread_refusal(self, config: CalibrationConfig) -> str | None:
        """Why the bootstrap says the data do not pin the fit down, or None."""
        q = self.quality
        rotation = q.get("shift_rotation_spread_deg", 0.0)
        translation = q.get("shift_translation_spread_m", 0.0)
        if not (rotation <= config.max_rotation_spread_deg
                and translation <= config.max_translation_spread_m):  # fmt: skip
            return (f"clock shift not pinned down to a frame: the frames fit about as well "
                    f"a frame earlier or later, with the pose {rotation:.1f} deg and "
                    f"{100 * translation:.1f} cm away (turning in place, a time shift looks "
                    f"like a rotation)")  # fmt: skip
        if not q.get("rotation_spread_deg", 0.0) <= config.max_rotation_spread_deg:
            return (f"rotation not pinned down: bootstrap spread "
                    f"{q['rotation_spread_deg']:.1f} deg over "
                    f"{config.max_rotation_spread_deg:g} deg")  # fmt: skip
        if not q.get("translation_spread_m", 0.0) <= config.max_translation_spread_m:
            return (f"translation not pinned down: bootstrap spread "
                    f"{100 * q['translation_spread_m']:.1f} cm over "
                    f"{100 * config.max_translation_spread_m:.0f} cm")  # fmt: skip
        return None


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle of a rotation matrix, degrees (0 for the identity)."""
    cos = np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def facing(points: np.ndarray, skeleton: SkeletonModel) -> np.ndarray:
    """(frames, 3) unit facing direction of the body: up x (left-to-right), from the torso
    joints (shoulders, hips) as the skeleton labels them; NaN where they are missing."""
    l_sh, r_sh, l_hip, r_hip = (points[:, j] for j in skeleton.torso)
    across = (r_sh - l_sh) + (r_hip - l_hip)
    up = (l_sh + r_sh) / 2 - (l_hip + r_hip) / 2
    normal = np.cross(up, across)
    with np.errstate(invalid="ignore", divide="ignore"):
        return normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _residuals(transform: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(frames, joints) distance between transformed ``src`` and ``dst`` (NaN where unused)."""
    return np.linalg.norm(apply(transform, src) - dst, axis=2)


def calibrate_pair(
    reference: np.ndarray,
    ref_tracking: np.ndarray,
    other: np.ndarray,
    other_tracking: np.ndarray,
    skeleton: SkeletonModel,
    config: CalibrationConfig,
    start: np.ndarray | None = None,
) -> Calibration:
    """Fit ``other`` (frames, J, 3) onto ``reference`` from the joints both track
    (``*_tracking``, frames x J); see the module docstring, step 2. Each frame of ``other``
    is taken in its better labelling under the hypothesis: as reported or with left and
    right exchanged (a Kinect seeing the back reports the limbs mirrored; when both see the
    back, both mirror and the labels agree again). ``start``: a hypothesis to refine instead
    of RANSAC's (a neighbouring clock shift's fit)."""
    mirror = _mirror(skeleton)
    calib = _calibration_joints(skeleton)
    fine_use = _fit_joints(skeleton, config)
    ref_ok = ref_tracking == TRACKED
    labelled = (other, other[:, mirror])
    labelled_ok = (other_tracking == TRACKED, (other_tracking == TRACKED)[:, mirror])
    cal = [ref_ok & ok & calib for ok in labelled_ok]
    usable = (cal[0].sum(axis=1) >= config.min_joints) | (cal[1].sum(axis=1) >= config.min_joints)
    if usable.sum() < max(config.min_frames, 1):
        raise KinlogError(
            f"only {int(usable.sum())} paired frames where both sensors track at least "
            f"{config.min_joints} calibration joints; need {config.min_frames} inlier frames"
        )
    ref, ref_ok = reference[usable], ref_ok[usable]
    cal = [c[usable] for c in cal]
    views = [pos[usable] for pos in labelled]
    views_ok = [ok[usable] for ok in labelled_ok]
    src = [np.where(c[..., None], v, np.nan) for c, v in zip(cal, views, strict=True)]
    dst = [np.where(c[..., None], ref, np.nan) for c in cal]
    fine_ok = [ref_ok & ok & fine_use for ok in views_ok]
    scoring = (np.nan_to_num(ref), [np.nan_to_num(v) for v in views], fine_ok)
    best = _ransac(src, dst, cal, scoring, config) if start is None else start
    label = np.argmin(_labelling_costs(best, *scoring, config), axis=0)  # 1: left/right swapped
    with np.errstate(invalid="ignore"):
        medians = np.stack([np.nanmedian(_residuals(best, s, d), axis=1)
                            for s, d in zip(src, dst, strict=True)])  # fmt: skip
    medians = np.where(np.isfinite(medians), medians, np.inf)
    keep = np.take_along_axis(medians, label[None], axis=0)[0] < config.inlier_m
    chosen = np.where(label[:, None, None] == 1, views[1], views[0])
    chosen_ok = np.where(label[:, None] == 1, views_ok[1], views_ok[0])
    opposite = _opposite_facing(best, chosen, ref, skeleton)  # a guard: the labels agree now
    keep &= ~opposite
    mask = ref_ok & chosen_ok & fine_use
    src_f = np.where(mask[..., None], chosen, np.nan)
    dst_f = np.where(mask[..., None], ref, np.nan)
    transform, joint_ok = best, mask & keep[:, None]
    mirrored = int((keep & (label == 1)).sum())
    if joint_ok.sum() < 3:  # nothing agrees with any hypothesis: no evidence, no fit
        return Calibration(best, float("inf"), int(keep.sum()), len(ref), mirrored, {},
                           _quality(best, src_f, dst_f, joint_ok, keep, config))  # fmt: skip
    for _ in range(2):
        transform = kabsch(src_f[joint_ok], dst_f[joint_ok])
        residual = _residuals(transform, src_f, dst_f)
        joint_ok = (
            mask & keep[:, None] & (residual < 3 * np.nanmedian(residual[mask & keep[:, None]]))
        )
    residual = np.where(joint_ok, _residuals(transform, src_f, dst_f), np.nan)
    per_joint = {
        skeleton.joints[j]: float(np.nanmedian(residual[:, j]))
        for j in range(residual.shape[1])
        if np.isfinite(residual[:, j]).any()
    }
    frame, joint = np.nonzero(joint_ok)
    return Calibration(
        transform,
        float(np.nanmedian(residual)) if np.isfinite(residual).any() else float("inf"),
        int(keep.sum()),
        len(ref),
        mirrored,
        per_joint,
        _quality(transform, src_f, dst_f, joint_ok, keep, config),
        points=(src_f[frame, joint], dst_f[frame, joint], frame),
    )


def _quality(
    transform: np.ndarray, src: np.ndarray, dst: np.ndarray, joint_ok: np.ndarray,
    keep: np.ndarray, config: CalibrationConfig,
) -> dict[str, float]:  # fmt: skip
    """Bootstrap spread of the fit over the inlier frames (95th percentile of the rotation
    angle and translation distance from ``transform``) and the spatial spread of those
    frames (RMS distance of their joint centroids from the mean, metres): a subject who
    never moved pins the translation less well."""
    frames = np.flatnonzero(keep & joint_ok.any(axis=1))
    if len(frames) < 2:
        return {"rotation_spread_deg": float("inf"), "translation_spread_m": float("inf"),
                "spatial_spread_m": 0.0}  # fmt: skip
    rng = np.random.default_rng(config.seed + 1)
    # Per-frame sums, so a resample's fit is a weighted sum of them (same fit as Kabsch
    # over the resampled frames' joints, without copying them).
    w = joint_ok[frames].astype(np.float64)
    x, y = np.nan_to_num(src[frames]), np.nan_to_num(dst[frames])
    count = w.sum(axis=1)
    sum_x, sum_y = np.einsum("fj,fjk->fk", w, x), np.einsum("fj,fjk->fk", w, y)
    sum_xy = np.einsum("fj,fjk,fjl->fkl", w, x, y)
    angles, shifts = [], []
    for _ in range(config.bootstrap):
        times = np.bincount(rng.integers(0, len(frames), len(frames)), minlength=len(frames))
        fit = fit_moments(float(times @ count), times @ sum_x, times @ sum_y,
                          np.einsum("f,fkl->kl", times.astype(np.float64), sum_xy))  # fmt: skip
        angles.append(rotation_angle_deg(fit[:3, :3].T @ transform[:3, :3]))
        shifts.append(float(np.linalg.norm(fit[:3, 3] - transform[:3, 3])))
    with np.errstate(invalid="ignore"):
        centres = np.nanmean(np.where(joint_ok[frames, :, None], dst[frames], np.nan), axis=1)
    spread = float(np.sqrt(np.nanmean(np.sum((centres - np.nanmean(centres, 0)) ** 2, 1))))
    return {
        "rotation_spread_deg": float(np.percentile(angles, 95)) if angles else 0.0,
        "translation_spread_m": float(np.percentile(shifts, 95)) if shifts else 0.0,
        "spatial_spread_m": spread,
    }


def _labelling_costs(transform: np.ndarray, reference: np.ndarray, views: list[np.ndarray],
                     oks: list[np.ndarray], config: CalibrationConfig) -> np.ndarray:  # fmt: skip
    """(2, frames) truncated cost of each frame under ``transform`` as reported and with
    left and right exchanged (``views``, NaN-free), over the joints of the final fit
    (``oks``: tracked in both, per labelling); the exchanged one pays ``MIRROR_PENALTY``:
    a standing, symmetric torso seen from behind fits as well with the labels as reported
    and the sensor put in front of the subject, and only the limbs (or a tie-break) tell
    which is true."""
    costs = []
    for view, ok in zip(views, oks, strict=True):
        diff = apply(transform, view) - reference
        r2 = np.einsum("fjk,fjk->fj", diff, diff)
        costs.append(np.where(ok.sum(axis=1) >= config.min_joints,
                              truncated_cost(r2, ok, config.inlier_m), 1.0))  # fmt: skip
    out = np.stack(costs)
    out[1] += MIRROR_PENALTY
    return out


def _ransac(src: list[np.ndarray], dst: list[np.ndarray], mask: list[np.ndarray],
            scoring: tuple[np.ndarray, list[np.ndarray], list[np.ndarray]],
            config: CalibrationConfig) -> np.ndarray:  # fmt: skip
    """The one-frame hypothesis (a frame in one of its labellings, on the calibration
    joints ``mask``) with the lowest total truncated cost over the frames, each frame in its
    better labelling (`_labelling_costs` over ``scoring``: reference, labellings, joints)."""
    rng = np.random.default_rng(config.seed)
    options = np.flatnonzero(np.concatenate([m.sum(axis=1) >= config.min_joints for m in mask]))
    draws = rng.choice(options, size=min(config.hypotheses, len(options)), replace=False)
    frames = len(src[0])
    # Every hypothesis is scored on a sample of frames first, the best few on all of them.
    reference, views, oks = scoring

    def frames_of(count: int) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        pick = np.linspace(0, frames - 1, min(frames, count)).astype(int)
        return reference[pick], [v[pick] for v in views], [ok[pick] for ok in oks]

    sampled, scored_on = frames_of(RANSAC_SAMPLE), frames_of(RANSAC_SCORE_FRAMES)
    scored = []
    for draw in draws:
        k, frame = divmod(int(draw), frames)
        hypothesis = kabsch(src[k][frame][mask[k][frame]], dst[k][frame][mask[k][frame]])
        scored.append((float(_labelling_costs(hypothesis, *sampled, config).min(axis=0).sum()),
                       hypothesis))  # fmt: skip
    best, best_cost = np.eye(4), np.inf
    for _, hypothesis in sorted(scored, key=lambda c: c[0])[:RANSAC_FINAL]:
        cost = float(_labelling_costs(hypothesis, *scored_on, config).min(axis=0).sum())
        if cost < best_cost:
            best, best_cost = hypothesis, cost
    return best


def _opposite_facing(
    transform: np.ndarray, src: np.ndarray, dst: np.ndarray, skeleton: SkeletonModel
) -> np.ndarray:
    """Frames whose two skeletons face opposite ways once transformed (one is mirrored)."""
    moved = facing(apply(transform, src), skeleton)
    here = facing(dst, skeleton)
    with np.errstate(invalid="ignore"):
        return np.einsum("fc,fc->f", moved, here) < 0


def tracked_pairs(
    ref_tracking: np.ndarray, other_tracking: np.ndarray, skeleton: SkeletonModel
) -> np.ndarray:
    """Calibration joints both sensors report as tracked (not inferred), frame by frame."""
    return (ref_tracking == TRACKED) & (other_tracking == TRACKED) & _calibration_joints(skeleton)


def _calibration_joints(skeleton: SkeletonModel) -> np.ndarray:
    """(J,) the joints RANSAC and the labelling use (`CALIBRATION_JOINTS`, else all)."""
    names = CALIBRATION_JOINTS.get(skeleton.name, skeleton.joints)
    return np.isin(np.arange(skeleton.n_joints), [skeleton.index(n) for n in names])


@dataclass
class SensorOutcome:
    """What calibration did with one Kinect: ``calibrated`` (new transform written),
    ``kept`` (existing extrinsics kept; ``change`` says how far the new fit is from them),
    or ``refused`` (``reason``; left uncalibrated)."""

    status: str
    fit: Calibration | None = None
    reason: str = ""
    change: dict[str, float] | None = None

    def to_dict(self) -> dict[str, object]:
        """The ``calibrate --json`` entry of this sensor."""
        doc: dict[str, object] = {"status": self.status}
        if self.fit is not None:
            doc |= self.fit.to_dict()
        if self.reason:
            doc["reason"] = self.reason
        if self.change is not None:
            doc["change_from_kept"] = self.change
        return doc


def _shifted_rows(plan: SyncPlan, a: int, b: int,
                  shift_ns: int) -> tuple[np.ndarray, np.ndarray, int]:  # fmt: skip
    """Rows of ``a`` and ``b`` paired (nearest frame within half a grid period) when ``b``'s
    clock is moved by ``shift_ns``, and the median time from b's paired frames to a's (ns):
    what moves the shift so paired frames coincide."""
    ta, tb = plan.sources[a].times_ns, plan.sources[b].times_ns + np.int64(shift_ns)
    if not len(ta) or not len(tb):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    idx = np.clip(np.searchsorted(tb, ta), 1, max(len(tb) - 1, 1)) if len(tb) > 1 else \
        np.zeros(len(ta), np.int64)  # fmt: skip
    before = np.clip(idx - 1, 0, len(tb) - 1)
    nearer = np.where(np.abs(tb[before] - ta) <= np.abs(tb[idx] - ta), before, idx)
    close = np.abs(tb[nearer] - ta) <= plan.grid.period_ns / 2
    lag = int(np.median(ta[close] - tb[nearer[close]])) if close.any() else 0
    return plan.sources[a].rows[close], plan.sources[b].rows[nearer[close]], lag


def _mirror(skeleton: SkeletonModel) -> np.ndarray:
    """The joint permutation that exchanges left and right (what a Kinect seeing the back
    reports)."""
    out = np.arange(skeleton.n_joints)
    for left, right in skeleton.left_right:
        out[left], out[right] = right, left
    return out


def _fit_joints(skeleton: SkeletonModel, config: CalibrationConfig) -> np.ndarray:
    """(J,) the joints the final least squares (and the cost) use: every joint on the
    skeletons of ``REFINE_ON_EVERY_JOINT`` with ``all_joints``, else the calibration joints."""
    if config.all_joints and skeleton.name in REFINE_ON_EVERY_JOINT:
        return np.ones(skeleton.n_joints, dtype=bool)
    return _calibration_joints(skeleton)


def frame_costs(transform: np.ndarray, reference: np.ndarray, ref_ok: np.ndarray,
                other: np.ndarray, other_ok: np.ndarray, mirror: np.ndarray,
                config: CalibrationConfig) -> np.ndarray:  # fmt: skip
    """Per paired frame, the truncated cost (`spacetime.truncated_cost`, ``tau`` =
    ``inlier_m``) of ``other`` (frames, J, 3) moved by ``transform`` against ``reference``,
    over joints tracked in both (``*_ok``), in the frame's better labelling (as reported, or
    left and right exchanged); inf for frames with fewer than ``min_joints`` such joints."""
    moved = apply(transform, np.nan_to_num(other))
    per_frame = []
    for labels in (np.arange(other.shape[1]), mirror):
        ok = ref_ok & other_ok[:, labels]
        r2 = np.sum((moved[:, labels] - np.nan_to_num(reference)) ** 2, axis=2)
        cost = truncated_cost(r2, ok, config.inlier_m)
        per_frame.append(np.where(ok.sum(axis=1) >= config.min_joints, cost, np.inf))
    return np.minimum(per_frame[0], per_frame[1])


def fit_cost(transform: np.ndarray, reference: np.ndarray, ref_ok: np.ndarray,
             other: np.ndarray, other_ok: np.ndarray, mirror: np.ndarray,
             config: CalibrationConfig) -> float:  # fmt: skip
    """The mean of `frame_costs` over the frames that count (inf when none does): what
    tells one clock shift of a pair from another."""
    frames = frame_costs(transform, reference, ref_ok, other, other_ok, mirror, config)
    frames = frames[np.isfinite(frames)]
    return float(frames.mean()) if len(frames) else float("inf")


Gathered = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]


def _gather(session: Session, plan: SyncPlan, views: list[SensorView], a: int, b: int,
            shift_ns: int) -> Gathered:  # fmt: skip
    """Positions (own frames) and tracking of ``a``'s and ``b``'s frames paired with ``b``'s
    clock moved by ``shift_ns`` (at most ``MAX_FRAMES``, spread evenly), the sub-frame lag
    of the pairing (`_shifted_rows`) and ``a``'s rows."""
    rows_a, rows_b, lag = _shifted_rows(plan, a, b, shift_ns)
    if len(rows_a):
        pick = np.linspace(0, len(rows_a) - 1, min(len(rows_a), MAX_FRAMES)).astype(int)
        rows_a, rows_b = rows_a[pick], rows_b[pick]
    ref_pos, ref_track = views[a].gather(rows_a, local=True)
    pos, track = views[b].gather(rows_b, local=True)
    return ref_pos, ref_track, pos, track, lag, rows_a


def _pair(session: Session, plan: SyncPlan, a: int, b: int, config: CalibrationConfig,
          views: list[SensorView], shift_ns: int = 0,
          start: np.ndarray | None = None) -> Calibration:  # fmt: skip
    """Fit Kinect ``b`` onto Kinect ``a`` (both by index) from their frames paired after
    moving ``b``'s clock by ``shift_ns`` (0: the manifest's offsets), with its cost;
    ``start``: refine this hypothesis instead of running RANSAC."""
    ref_pos, ref_track, pos, track, _, _ = _gather(session, plan, views, a, b, shift_ns)
    skeleton = session.skeleton
    fit = calibrate_pair(ref_pos, ref_track, pos, track, skeleton, config, start)
    use = _fit_joints(skeleton, config)
    cost = fit_cost(fit.to_reference, ref_pos, (ref_track == TRACKED) & use, pos,
                    (track == TRACKED) & use, _mirror(skeleton), config)  # fmt: skip
    return replace(fit, cost=cost, shift_ns=int(shift_ns))


def transform_change(old: np.ndarray, new: np.ndarray) -> dict[str, float]:
    """How far transform ``new`` is from ``old``: rotation (deg) and translation (m)."""
    return {"rotation_deg": round(rotation_angle_deg(old[:3, :3].T @ new[:3, :3]), 4),
            "translation_m": round(float(np.linalg.norm(old[:3, 3] - new[:3, 3])), 5)}  # fmt: skip


@dataclass
class PairFit:
    """The calibration of one pair of Kinects: ``fit`` maps ``b``'s frame onto ``a``'s at
    the clock shift ``fit.shift_ns`` of ``b`` (None when no fit could be made). ``reason``:
    why it cannot carry a sensor (None: it can); ``supports``: whether its
    correspondences count in the joint refinement (enough agreeing frames, not ambiguous)."""

    a: int
    b: int
    fit: Calibration | None
    reason: str | None
    supports: bool

    @property
    def variance(self) -> float:
        """The pair's bootstrap spreads, squared, in units of the limits: the tree's cost."""
        q = self.fit.quality if self.fit is not None else {}
        rotation = max(q.get("rotation_spread_deg", np.inf), q.get("shift_rotation_spread_deg", 0))
        translation = max(q.get("translation_spread_m", np.inf),
                          q.get("shift_translation_spread_m", 0))  # fmt: skip
        return float(rotation**2 + (translation / 0.04) ** 2)


def _scan_frames(plan: SyncPlan, views: list[SensorView], i: int, use: np.ndarray,
                 window: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Sensor ``i``'s frames of the fused body within ``window`` (session ns): times,
    positions in its own frame, tracked joints of the set ``use``."""
    source = plan.sources[i]
    inside = (source.times_ns >= window[0]) & (source.times_ns <= window[1])
    pos, track = views[i].gather(source.rows[inside], local=True)
    return source.times_ns[inside], pos, (track == TRACKED) & use


def _candidates(scan: ShiftScan, config: CalibrationConfig) -> list[int]:
    """The shifts worth a full fit: the scan's best local minima within ``SCAN_PRUNE`` of
    the best cost, and the manifest's pairing (shift 0) when it is no worse than that."""
    shifts = candidate_shifts(scan, config.shift_candidates, SEPARATION_NS)
    if not shifts:
        return [0]
    best = float(scan.cost[np.searchsorted(scan.shifts_ns, shifts[0])])
    keep = [s for s in shifts
            if scan.cost[np.searchsorted(scan.shifts_ns, s)] <= SCAN_PRUNE * best]  # fmt: skip
    zero = int(np.searchsorted(scan.shifts_ns, 0))
    if (zero < len(scan.shifts_ns) and scan.shifts_ns[zero] == 0
            and scan.cost[zero] <= SCAN_PRUNE * best
            and all(abs(s) > scan.period_ns * FINE_SLOTS for s in keep)):  # fmt: skip
        keep.append(0)
    return keep


def _fit_pair(session: Session, plan: SyncPlan, views: list[SensorView], a: int, b: int,
              config: CalibrationConfig, scan: ShiftScan | None) -> PairFit:  # fmt: skip
    """Calibrate one pair (module docstring, steps 2-4) at the scan's candidate shifts
    (without a scan: at the manifest's pairing only)."""
    shifts = [0] if scan is None else _candidates(scan, config)
    fits, first_error = [], None
    for shift in shifts:
        try:
            fits.append(_pair(session, plan, a, b, config, views, shift))
        except (KinlogError, np.linalg.LinAlgError) as err:
            first_error = first_error or str(err)
    if not fits:
        return PairFit(a, b, None, first_error or "no paired frames", False)
    fits.sort(key=lambda f: f.cost)
    best = _fine_shift(session, plan, views, a, b, config, fits[0]) if scan is not None \
        else fits[0]  # fmt: skip
    reason = best.refusal(config)
    weak = best.weakness(config)
    for other in fits[1:]:
        if abs(other.shift_ns - best.shift_ns) <= FINE_SLOTS * plan.grid.period_ns:
            continue
        apart = rotation_angle_deg(other.to_reference[:3, :3].T @ best.to_reference[:3, :3])
        if (other.cost <= best.cost * AMBIGUOUS_RATIO and apart > AMBIGUOUS_DEG
                and other.weakness(config) is None):  # fmt: skip
            reason = weak = (
                f"ambiguous: clock shifts {best.shift_ns / 1e6:.0f} ms and "
                f"{other.shift_ns / 1e6:.0f} ms explain the frames about equally well "
                f"(cost {best.cost:.3f} and {other.cost:.3f}) with poses {apart:.0f} deg "
                f"apart: a uniform motion (a spin in place, a circle at constant speed) "
                f"makes a time shift look like a rotation")  # fmt: skip
            break
    return PairFit(a, b, best, reason, weak is None)


def _fine_shift(session: Session, plan: SyncPlan, views: list[SensorView], a: int, b: int,
                config: CalibrationConfig, fit: Calibration) -> Calibration:  # fmt: skip
    """``fit`` moved to the best slot within ``FINE_SLOTS`` of its shift, each slot refitted
    from its transform, then by the sub-frame lag that makes the paired frames coincide.

    How well the data pin the slot goes into the quality record: a block bootstrap (blocks
    of ``BLOCK_FRAMES``) over the frames all slots pair picks the cheapest slot each time,
    and ``shift_rotation_spread_deg`` / ``shift_translation_spread_m`` are the 95th
    percentiles of how far its pose is from the chosen one. Turning in place, a frame's
    shift is nearly a rotation about the body and the slots cost about the same."""
    use = _fit_joints(session.skeleton, config)
    mirror = _mirror(session.skeleton)
    period = plan.grid.period_ns
    slots: list[tuple[Calibration, np.ndarray, np.ndarray]] = []
    for k in range(-FINE_SLOTS, FINE_SLOTS + 1):
        shift = fit.shift_ns + round(k * period)
        try:
            moved = fit if k == 0 else _pair(session, plan, a, b, config, views, shift,
                                             start=fit.to_reference)  # fmt: skip
        except (KinlogError, np.linalg.LinAlgError):
            continue
        ref_pos, ref_track, pos, track, _, rows = _gather(session, plan, views, a, b, shift)
        costs = frame_costs(moved.to_reference, ref_pos, (ref_track == TRACKED) & use, pos,
                            (track == TRACKED) & use, mirror, config)  # fmt: skip
        slots.append((moved, rows, costs))
    common = slots[0][1]
    for _, rows, _ in slots[1:]:
        common = np.intersect1d(common, rows)
    table = np.stack([costs[np.searchsorted(rows, common)] for _, rows, costs in slots]) \
        if len(common) else np.zeros((len(slots), 0))  # fmt: skip
    table = table[:, np.isfinite(table).all(axis=0)]
    if not table.shape[1]:
        best = min(range(len(slots)), key=lambda i: slots[i][0].cost)
        angles, moves = [0.0], [0.0]
    else:
        best = int(np.argmin(table.mean(axis=1)))
        blocks = [table[:, i : i + BLOCK_FRAMES].mean(axis=1)
                  for i in range(0, table.shape[1], BLOCK_FRAMES)]  # fmt: skip
        block_means = np.stack(blocks, axis=1)
        rng = np.random.default_rng(config.seed + 2)
        angles, moves = [], []
        chosen = slots[best][0].to_reference
        for _ in range(config.bootstrap):
            pick = rng.integers(0, block_means.shape[1], block_means.shape[1])
            again = slots[int(np.argmin(block_means[:, pick].mean(axis=1)))][0].to_reference
            angles.append(rotation_angle_deg(chosen[:3, :3].T @ again[:3, :3]))
            moves.append(float(np.linalg.norm(chosen[:3, 3] - again[:3, 3])))
    fit = slots[best][0]
    quality = {**fit.quality, "shift_rotation_spread_deg": float(np.percentile(angles, 95)),
               "shift_translation_spread_m": float(np.percentile(moves, 95))}  # fmt: skip
    _, _, lag = _shifted_rows(plan, a, b, fit.shift_ns)
    return replace(fit, shift_ns=fit.shift_ns + lag, quality=quality)


def _tree(pairs: dict[tuple[int, int], PairFit],
          root: int) -> dict[int, tuple[int, PairFit]]:  # fmt: skip
    """Sensor -> (parent, pair) of the tree of supporting pairs from ``root`` that
    accumulates the least bootstrap variance (`PairFit.variance`; Dijkstra)."""
    best: dict[int, float] = {root: 0.0}
    parent: dict[int, tuple[int, PairFit]] = {}
    heap = [(0.0, root)]
    done: set[int] = set()
    while heap:
        dist, node = heapq.heappop(heap)
        if node in done:
            continue
        done.add(node)
        for (a, b), pair in pairs.items():
            if not pair.supports or node not in (a, b):
                continue
            other = b if node == a else a
            step = pair.variance
            if np.isfinite(step) and dist + step < best.get(other, np.inf):
                best[other] = dist + step
                parent[other] = (node, pair)
                heapq.heappush(heap, (dist + step, other))
    return parent


def _place(tree: dict[int, tuple[int, PairFit]],
           root: int) -> tuple[dict[int, np.ndarray], dict[int, int]]:  # fmt: skip
    """Each reached sensor's pose (to the root) and clock shift, composed along the tree."""
    poses, shifts = {root: np.eye(4)}, {root: 0}
    pending = dict(tree)
    while pending:
        for node, (up, pair) in list(pending.items()):
            if up not in poses:
                continue
            assert pair.fit is not None
            if pair.b == node:  # the fit maps node's frame onto up's
                poses[node] = poses[up] @ pair.fit.to_reference
                shifts[node] = shifts[up] + pair.fit.shift_ns
            else:
                poses[node] = poses[up] @ np.linalg.inv(pair.fit.to_reference)
                shifts[node] = shifts[up] - pair.fit.shift_ns
            del pending[node]
    return poses, shifts


def _links(pairs: dict[tuple[int, int], PairFit], shifts: dict[int, int],
           period_ns: float) -> list[tuple[PairFit, Link]]:  # fmt: skip
    """The supporting pairs between placed sensors whose clock shift agrees with the
    tree's (within half a frame), as refinement links (at most ``REFINE_FRAMES`` frames)."""
    out = []
    for pair in pairs.values():
        fit = pair.fit
        if (not pair.supports or fit is None or fit.points is None
                or pair.a not in shifts or pair.b not in shifts):  # fmt: skip
            continue
        if abs(shifts[pair.b] - shifts[pair.a] - fit.shift_ns) > period_ns / 2:
            continue
        src, dst, frame = fit.points
        frames = np.unique(frame)
        if len(frames) > REFINE_FRAMES:
            chosen = frames[np.linspace(0, len(frames) - 1, REFINE_FRAMES).astype(int)]
            keep = np.isin(frame, chosen)
            src, dst, frame = src[keep], dst[keep], frame[keep]
        out.append((pair, Link(pair.a, pair.b, src, dst, frame)))
    return out


def _unreached(pairs: dict[tuple[int, int], PairFit], sensor: int, root: int,
               names: list[str]) -> str:  # fmt: skip
    """Why ``sensor`` has no supporting path to the reference: its pairs' reasons,
    the reference's first."""
    mine = [p for p in pairs.values() if sensor in (p.a, p.b)]
    mine.sort(key=lambda p: root not in (p.a, p.b))
    parts = []
    for p in mine:
        other = names[p.b if p.a == sensor else p.a]
        why = p.reason or "no supporting path from it to the reference"
        parts.append(why if other == names[root] else f"with {other}: {why}")
    return "; ".join(parts) or "no other sensor to pair with"


def calibrate_sensors(
    session: Session,
    reference: str | None = None,
    config: CalibrationConfig | None = None,
    force: bool = False,
    check_offsets: bool = True,
) -> dict[str, SensorOutcome]:
    """Calibrate every non-reference Kinect (module docstring) and save the manifest; per
    sensor what was done. Raises only for a bad ``reference``. ``check_offsets``: scan each
    pair's clock shifts (step 1); without, pairs are fitted at the manifest's offsets only."""
    config = config or CalibrationConfig()
    manifest = session.manifest
    reference = reference or manifest.reference
    names = [s.name for s in manifest.kinects]
    if reference not in names:
        raise KinlogError(f"--reference {reference!r} is not a kinect of the session")
    changed_reference = reference != manifest.reference
    manifest = replace(manifest, reference=reference)
    session.manifest = manifest
    plan = session.plan()
    views = session.sensors()
    ref_index = names.index(reference)
    period = plan.grid.period_ns
    use = _fit_joints(session.skeleton, config)
    mirror = _mirror(session.skeleton)
    frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    if check_offsets and len(names) > 1:
        ref_times = plan.sources[ref_index].times_ns
        middle = int(np.median(ref_times)) if len(ref_times) else 0
        half = SCAN_HALF_WINDOW_S * 1e9 + (config.max_clock_offset_s or np.inf) * 1e9
        window = (int(max(middle - half, -SAFE_NS)), int(min(middle + half, SAFE_NS)))
        frames = {i: _scan_frames(plan, views, i, use, window) for i in range(len(names))}
    max_shift = None if config.max_clock_offset_s is None else config.max_clock_offset_s * 1e9
    pairs: dict[tuple[int, int], PairFit] = {}
    for a, b in combinations(range(len(names)), 2):
        if b == ref_index:  # the reference is always the pair's "a": fits map onto it
            a, b = b, a
        scan = None
        if frames:
            scan = scan_shifts(frames[a], frames[b], period, mirror, tau_m=2 * config.inlier_m,
                               max_shift_ns=max_shift, min_joints=config.min_joints)  # fmt: skip
        pairs[a, b] = _fit_pair(session, plan, views, a, b, config, scan)
    tree = _tree(pairs, ref_index)
    poses, shifts = _place(tree, ref_index)
    used = _links(pairs, shifts, period)
    links = [link for _, link in used]
    refined = refine(poses, links, {ref_index}) if links else poses
    spreads = bootstrap(refined, links, {ref_index}, config.bootstrap, config.seed) \
        if links else {}  # fmt: skip
    fits: dict[int, Calibration] = {}
    errors: dict[int, str] = {}
    new_offsets: dict[int, int] = {}
    for b in range(len(names)):
        if b == ref_index:
            continue
        if b not in tree:
            errors[b] = _unreached(pairs, b, ref_index, names)
            own = pairs.get((ref_index, b))
            if own is not None and own.fit is not None:
                fits[b] = own.fit
            continue
        fit = _refined_fit(b, tree[b], used, refined, spreads.get(b), poses[b], names,
                           ref_index, _path_shift_spread(tree, b))  # fmt: skip
        fits[b] = replace(fit, shift_ns=shifts[b])
        why = fits[b].refusal(config)
        if why is not None:
            errors[b] = why
        elif abs(shifts[b]) >= period / 4:  # the fit pairs other moments than the manifest
            new_offsets[b] = manifest.kinects[b].clock_offset_ns + shifts[b]
    placed = {b for b in fits if b not in errors}
    outcomes: dict[str, SensorOutcome] = {}
    for spec in manifest.kinects:
        i = names.index(spec.name)
        if i == ref_index:
            manifest = manifest.with_source(replace(
                spec, to_global=np.eye(4), calibration={},
                transform_source="given" if changed_reference else spec.origin))  # fmt: skip
            continue
        result = fits.get(i)
        had = spec.origin in ("calibration", "given") and not changed_reference
        if i in placed and result is not None:
            if had and not force:
                outcomes[spec.name] = SensorOutcome(
                    "kept", result, change=transform_change(spec.to_global, result.to_reference)
                )
                continue
            outcomes[spec.name] = SensorOutcome(
                "calibrated",
                result,
                change=transform_change(spec.to_global, result.to_reference) if had else None,
            )
            record = {"method": "skeleton", **result.to_dict()}
            offset = spec.clock_offset_ns
            if i in new_offsets:  # the fit found the clock offset that pairs the same poses
                record["clock_offset_was_ns"], offset = offset, new_offsets[i]
            manifest = manifest.with_source(replace(
                spec, to_global=result.to_reference, transform_source="calibration",
                calibration=record, clock_offset_ns=offset))  # fmt: skip
        else:
            reason = errors.get(i, "no usable frames")
            outcomes[spec.name] = SensorOutcome("refused", result, reason)
            if had and not force:
                continue  # a refused new fit does not throw away known extrinsics
            record = {"method": "skeleton", "refused": reason,
                      **({} if result is None else result.to_dict())}  # fmt: skip
            manifest = manifest.with_source(
                replace(spec, to_global=np.eye(4), transform_source="refused", calibration=record)
            )
    manifest.save(session.directory)
    session.manifest = manifest
    return outcomes


def _path_shift_spread(tree: dict[int, tuple[int, PairFit]], sensor: int) -> tuple[float, float]:
    """The clock-shift spreads (`_fine_shift`) of the pairs on the sensor's path to the
    reference, added in quadrature: how far a frame's doubt moves its pose."""
    rotation = translation = 0.0
    node = sensor
    while node in tree:
        node, pair = tree[node]
        q = pair.fit.quality if pair.fit is not None else {}
        rotation += q.get("shift_rotation_spread_deg", 0.0) ** 2
        translation += q.get("shift_translation_spread_m", 0.0) ** 2
    return float(np.sqrt(rotation)), float(np.sqrt(translation))


def _refined_fit(sensor: int, step: tuple[int, PairFit], used: list[tuple[PairFit, Link]],
                 refined: dict[int, np.ndarray], spread: tuple[float, float] | None,
                 start: np.ndarray, names: list[str], root: int,
                 shift_spread: tuple[float, float]) -> Calibration:  # fmt: skip
    """The sensor's calibration after the joint refinement: its tree pair's record with the
    refined pose, the median residual over all its links, the refinement's bootstrap, the
    clock-shift spreads of its path."""
    parent, pair = step
    assert pair.fit is not None
    mine = [(p, link) for p, link in used if sensor in (link.a, link.b)]
    residual = np.concatenate([residuals(refined, link) for _, link in mine]) if mine \
        else np.zeros(0)  # fmt: skip
    rotation_spread, translation_spread = spread if spread is not None else (np.inf, np.inf)
    pose = refined.get(sensor, start)
    quality = {
        **pair.fit.quality,
        "rotation_spread_deg": rotation_spread,
        "translation_spread_m": translation_spread,
        "pair_rotation_spread_deg": pair.fit.quality.get("rotation_spread_deg", np.inf),
        "pair_translation_spread_m": pair.fit.quality.get("translation_spread_m", np.inf),
        "refinement_change_deg": rotation_angle_deg(start[:3, :3].T @ pose[:3, :3]),
        "refinement_change_m": float(np.linalg.norm(start[:3, 3] - pose[:3, 3])),
        "shift_rotation_spread_deg": shift_spread[0],
        "shift_translation_spread_m": shift_spread[1],
    }
    partners = sorted({names[link.a if link.b == sensor else link.b] for _, link in mine})
    return replace(
        pair.fit,
        to_reference=pose,
        median_residual_m=float(np.median(residual)) if len(residual) else float("inf"),
        quality=quality,
        via="" if parent == root else names[parent],
        links=tuple(partners),
        points=None,
    )


def calibrate_session(
    session: Session,
    reference: str | None = None,
    config: CalibrationConfig | None = None,
    force: bool = False,
) -> dict[str, Calibration]:
    """Every Kinect's transform to ``reference`` (default: the manifest's), from the sync
    grid's paired frames in each sensor's own frame; saves the manifest with the new
    reference, ``to_global`` and calibration residuals (see `calibrate_sensors`). Returns
    the accepted fits; raises naming every refused sensor when none was accepted."""
    outcomes = calibrate_sensors(session, reference, config, force)
    accepted = {n: o.fit for n, o in outcomes.items()
                if o.status in ("calibrated", "kept") and o.fit is not None}  # fmt: skip
    if outcomes and not accepted:
        reasons = "; ".join(f"{n}: {o.reason}" for n, o in outcomes.items())
        raise KinlogError(f"no sensor calibrated to {session.manifest.reference}: {reasons}")
    return accepted


def calibration_error(session: Session) -> dict[str, dict[str, float]] | None:
    """Each Kinect's ``to_global`` against the true one in ``truth/extrinsics.toml`` (what
    ``kinlog simulate`` writes): rotation error in degrees, translation error in metres.
    None for a session without that file (a real capture)."""
    path = session.directory / "truth" / "extrinsics.toml"
    if not path.is_file():
        return None
    truth = tomllib.loads(path.read_text(encoding="utf-8"))
    errors = {}
    for spec in session.manifest.kinects:
        if spec.name not in truth:
            continue
        true = np.asarray(truth[spec.name]["matrix"], dtype=float)
        rotation = rotation_angle_deg(spec.to_global[:3, :3].T @ true[:3, :3])
        translation = float(np.linalg.norm(spec.to_global[:3, 3] - true[:3, 3]))
        errors[spec.name] = {
            "rotation_deg": round(rotation, 4),
            "translation_m": round(translation, 5),
        }
    return errors
