"""Extrinsics from the people in the scene: each Kinect's rigid transform to the reference.

Most recordings have no checkerboard calibration (the real dual Azure set has none), but
every frame in which two sensors track the same body gives point correspondences: the same
joints seen in two camera frames. Per sensor:

1. pair the sensor's frames with the reference's on the sync grid, and keep joints both
   report as *tracked* (inferred joints are guesses);
2. RANSAC over frames: a rigid fit (Kabsch/Umeyama without scale) to one frame's joints is
   scored by how many frames it explains (median joint residual under ``inlier_m``); the
   best hypothesis wins;
3. leave out frames where the two skeletons, once transformed, face opposite ways: a Kinect
   that sees the subject from behind reports the limbs mirrored, and only then do its
   left/right joints disagree with the other sensor's (when both see the back, both mirror,
   and the correspondences are still the same physical points);
4. least squares over every joint of the inlier frames, twice, dropping joints whose
   residual exceeds ``3 x`` the median the second time;
5. evidence: the fit is kept only with at least ``min_frames`` *inlier* frames (not merely
   paired ones: one inlier frame of 13 once gave a fit 155 degrees off with a plausible
   3.7 cm residual), a median residual under ``max_residual_m`` and a bootstrap over the
   inlier frames (``bootstrap`` resamples) whose 95th-percentile rotation and translation
   spread stay under ``max_rotation_spread_deg`` and ``max_translation_spread_m``. The
   quality record (inlier frames, residual, bootstrap spreads, the frames' spatial spread)
   goes into the manifest whether the fit passed or was refused.

Sensors are calibrated one by one and one failing does not abort the others: it is marked
``refused`` with its reason (identity kept, ``transform_source = "refused"``), left out of
fusion, and listed. **Through overlapping sensors:** a sensor that shares too few frames
with the reference is tried against every sensor already calibrated (most shared frames
first), and its fit composed with that sensor's transform (a path in the graph of sensor
pairs; no joint refinement over the graph yet).

**Existing extrinsics are kept:** a sensor whose ``to_global`` came from a calibration or
was given (``transform_source`` ``calibration`` / ``given``; identity placeholders do not
count) keeps it unless ``force``; the new fit is still computed and its distance from the
kept one reported.

The result goes into the manifest's ``to_global`` with residuals per sensor and per joint.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from converters.schema import TRACKED
from converters.skeletons import SkeletonModel
from kinlog.errors import KinlogError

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

# Another clock offset's fit must explain this many times the frames to replace the current
# one; one within that factor, with a pose this far apart, makes the calibration ambiguous.
CLEARLY_MORE = 1.25
AMBIGUOUS_DEG = 5.0
SAME_OFFSET_NS = 100_000_000

# Skeletons whose final fit uses every joint both sensors track (CalibrationConfig.all_joints).
REFINE_ON_EVERY_JOINT = ("kinect_v2",)

# Paired frames used per sensor, spread evenly over the session: a rigid fit needs far fewer,
# and this bounds memory for hour-long captures.
MAX_FRAMES = 5000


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
    min_frames: int = 30
    """Least *inlier* frames (agreeing with the fit, not mirrored) for a usable fit: a
    second of frames, so one lucky frame cannot carry a transform."""
    max_residual_m: float = 0.06
    """Largest median joint residual of an accepted fit (Kinect noise plus bias: 1-3 cm)."""
    bootstrap: int = 30
    """Resamples of the inlier frames that measure how well the data pin the fit."""
    max_rotation_spread_deg: float = 1.0
    """Largest 95th-percentile bootstrap rotation difference of an accepted fit."""
    max_translation_spread_m: float = 0.04
    """Largest 95th-percentile bootstrap translation difference of an accepted fit."""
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
    """Least share of the paired, not mirrored frames that must agree with the fit: a
    wrong clock offset pairs frames of different moments, and a fit explaining a tenth of
    them is a coincidence."""
    seed: int = 0


@dataclass(frozen=True)
class Calibration:
    """One sensor's transform to the reference and how well it fits."""

    to_reference: np.ndarray  # 4x4: sensor frame -> reference frame
    median_residual_m: float
    inliers: int  # frames used in the final fit
    frames: int  # frames paired with the reference
    mirrored: int  # paired frames left out as facing opposite ways
    per_joint_m: dict[str, float]
    quality: dict[str, float] = field(default_factory=dict)
    """Bootstrap spreads and the frames' spatial spread (see the module docstring)."""
    via: str = ""
    """The sensor the fit was made against (the reference, or a calibrated neighbour)."""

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
        }

    def refusal(self, config: CalibrationConfig) -> str | None:
        """Why this fit is below the quality bar (module docstring, step 5), or None."""
        q = self.quality
        if self.inliers < config.min_frames:
            return (f"only {self.inliers} inlier frames of {self.frames} paired "
                    f"(need {config.min_frames})")  # fmt: skip
        if self.inliers < config.min_inlier_share * max(self.frames - self.mirrored, 1):
            return (f"only {self.inliers} of {self.frames - self.mirrored} paired, not "
                    f"mirrored frames agree with the fit (need "
                    f"{100 * config.min_inlier_share:.0f} %: clock offset wrong?)")  # fmt: skip
        if not self.median_residual_m <= config.max_residual_m:
            return (f"median residual {100 * self.median_residual_m:.1f} cm over "
                    f"{100 * config.max_residual_m:.0f} cm")  # fmt: skip
        if (rotation_angle_deg(self.to_reference[:3, :3]) < config.colocated_deg
                and np.linalg.norm(self.to_reference[:3, 3]) < config.colocated_m):  # fmt: skip
            return ("the fit puts the sensor where the other one stands, looking the same "
                    "way: a subject turning in place with a wrong clock offset looks like "
                    "that from every sensor")  # fmt: skip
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
    other: np.ndarray,
    both: np.ndarray,
    skeleton: SkeletonModel,
    config: CalibrationConfig,
    refine: np.ndarray | None = None,
) -> Calibration:
    """Fit ``other`` (frames, J, 3) onto ``reference`` over joints tracked in both (``both``,
    frames x J); see the module docstring for the steps. ``refine`` (frames x J): the joints
    of the final least squares when not ``both`` (every joint both track, limbs too)."""
    usable = both.sum(axis=1) >= config.min_joints
    ref, oth, mask = reference[usable], other[usable], both[usable]
    fine = mask if refine is None else refine[usable] | mask
    if len(ref) < max(config.min_frames, 1):
        raise KinlogError(
            f"only {len(ref)} paired frames where both sensors track at least "
            f"{config.min_joints} calibration joints; need {config.min_frames} inlier frames"
        )
    src = np.where(mask[..., None], oth, np.nan)
    dst = np.where(mask[..., None], ref, np.nan)
    best = _ransac(src, dst, mask, config)
    mirrored = _opposite_facing(best, src, dst, skeleton)
    keep = _inlier_frames(best, src, dst, config) & ~mirrored
    if refine is not None:
        mask = fine
        src = np.where(mask[..., None], oth, np.nan)
        dst = np.where(mask[..., None], ref, np.nan)
    transform, joint_ok = best, mask & keep[:, None]
    for _ in range(2):
        transform = kabsch(src[joint_ok], dst[joint_ok])
        residual = _residuals(transform, src, dst)
        joint_ok = (
            mask & keep[:, None] & (residual < 3 * np.nanmedian(residual[mask & keep[:, None]]))
        )
    residual = np.where(joint_ok, _residuals(transform, src, dst), np.nan)
    per_joint = {
        skeleton.joints[j]: float(np.nanmedian(residual[:, j]))
        for j in range(residual.shape[1])
        if np.isfinite(residual[:, j]).any()
    }
    inliers = int(keep.sum())
    return Calibration(
        transform,
        float(np.nanmedian(residual)) if np.isfinite(residual).any() else float("inf"),
        inliers,
        len(ref),
        int(mirrored.sum()),
        per_joint,
        _quality(transform, src, dst, joint_ok, keep, config),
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
    angles, shifts = [], []
    for _ in range(config.bootstrap):
        pick = rng.choice(frames, size=len(frames), replace=True)
        ok = joint_ok[pick]
        fit = kabsch(src[pick][ok], dst[pick][ok])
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


def _ransac(
    src: np.ndarray, dst: np.ndarray, mask: np.ndarray, config: CalibrationConfig
) -> np.ndarray:
    """The one-frame hypothesis that explains the most frames."""
    rng = np.random.default_rng(config.seed)
    draws = rng.choice(len(src), size=min(config.hypotheses, len(src)), replace=False)
    best, best_count = np.eye(4), -1
    for frame in draws:
        hypothesis = kabsch(src[frame][mask[frame]], dst[frame][mask[frame]])
        count = int(_inlier_frames(hypothesis, src, dst, config).sum())
        if count > best_count:
            best, best_count = hypothesis, count
    return best


def _inlier_frames(
    transform: np.ndarray, src: np.ndarray, dst: np.ndarray, config: CalibrationConfig
) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        median = np.nanmedian(_residuals(transform, src, dst), axis=1)
    return median < config.inlier_m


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
    names = CALIBRATION_JOINTS.get(skeleton.name, skeleton.joints)
    use = np.isin(np.arange(skeleton.n_joints), [skeleton.index(n) for n in names])
    return (ref_tracking == TRACKED) & (other_tracking == TRACKED) & use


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


def _shifted_rows(plan: SyncPlan, a: int, b: int, shift_ns: int) -> tuple[np.ndarray,
                                                                          np.ndarray]:  # fmt: skip
    """Rows of ``a`` and ``b`` paired (nearest frame within half a grid period) when ``b``'s
    clock is moved by ``shift_ns``: how calibration tries another clock offset."""
    ta, tb = plan.sources[a].times_ns, plan.sources[b].times_ns + np.int64(shift_ns)
    if not len(ta) or not len(tb):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    idx = np.clip(np.searchsorted(tb, ta), 1, max(len(tb) - 1, 1)) if len(tb) > 1 else \
        np.zeros(len(ta), np.int64)  # fmt: skip
    before = np.clip(idx - 1, 0, len(tb) - 1)
    nearer = np.where(np.abs(tb[before] - ta) <= np.abs(tb[idx] - ta), before, idx)
    close = np.abs(tb[nearer] - ta) <= plan.grid.period_ns / 2
    return plan.sources[a].rows[close], plan.sources[b].rows[nearer[close]]


def _pair(session: Session, plan: SyncPlan, a: int, b: int, config: CalibrationConfig,
          views: list[SensorView], shift_ns: int | None = None) -> Calibration:  # fmt: skip
    """Fit Kinect ``b`` onto Kinect ``a`` (both by index) from their paired grid frames (or,
    with ``shift_ns``, their frames paired after moving ``b``'s clock by that much)."""
    if shift_ns is None:
        both = np.flatnonzero((plan.rows[a] >= 0) & (plan.rows[b] >= 0))
        rows_a, rows_b = plan.rows[a, both], plan.rows[b, both]
    else:
        rows_a, rows_b = _shifted_rows(plan, a, b, shift_ns)
    if len(rows_a):
        pick = np.linspace(0, len(rows_a) - 1, min(len(rows_a), MAX_FRAMES)).astype(int)
        rows_a, rows_b = rows_a[pick], rows_b[pick]
    ref_pos, ref_track = views[a].gather(rows_a, local=True)
    pos, track = views[b].gather(rows_b, local=True)
    every = (ref_track == TRACKED) & (track == TRACKED)
    return calibrate_pair(ref_pos, pos, tracked_pairs(ref_track, track, session.skeleton),
                          session.skeleton, config,
                          every if config.all_joints
                          and session.skeleton.name in REFINE_ON_EVERY_JOINT else None)  # fmt: skip


def transform_change(old: np.ndarray, new: np.ndarray) -> dict[str, float]:
    """How far transform ``new`` is from ``old``: rotation (deg) and translation (m)."""
    return {"rotation_deg": round(rotation_angle_deg(old[:3, :3].T @ new[:3, :3]), 4),
            "translation_m": round(float(np.linalg.norm(old[:3, 3] - new[:3, 3])), 5)}  # fmt: skip


def _other_offsets(
    session: Session,
    plan: SyncPlan,
    ref: int,
    b: int,
    fit: Calibration,
    candidates: list[int],
    config: CalibrationConfig,
    views: list[SensorView],
    chosen: int | None = None,
) -> tuple[str | None, int | None, Calibration]:
    """Try ``b``'s other clock-offset candidates against the accepted ``fit``: returns (why
    the fit is ambiguous or None, a better offset or None, the fit to use). A periodic
    motion correlates at several lags; the right one pairs the same poses, so its fit
    explains clearly more frames. Two lags explaining about as many frames with poses
    ``AMBIGUOUS_DEG`` apart (a spin in place at the rig's centre) cannot be told apart."""
    current = session.manifest.kinects[b].clock_offset_ns
    best_offset, best = None, fit
    current = chosen if chosen is not None else current
    for offset in candidates:
        if abs(offset - current) < SAME_OFFSET_NS:
            continue
        try:
            base = session.manifest.kinects[b].clock_offset_ns
            other = _pair(session, plan, ref, b, config, views, offset - base)
        except KinlogError:
            continue
        if other.refusal(config) is not None:
            continue
        apart = rotation_angle_deg(other.to_reference[:3, :3].T @ best.to_reference[:3, :3])
        if other.inliers > best.inliers * CLEARLY_MORE:
            best_offset, best = offset, other
        elif other.inliers * CLEARLY_MORE >= best.inliers and apart > AMBIGUOUS_DEG:
            return (f"ambiguous: clock offsets {current / 1e6:.0f} ms and {offset / 1e6:.0f} "
                    f"ms explain {best.inliers} and {other.inliers} frames with poses "
                    f"{apart:.0f} deg apart (a periodic motion?)"), None, best  # fmt: skip
    return None, best_offset, best


def calibrate_sensors(
    session: Session,
    reference: str | None = None,
    config: CalibrationConfig | None = None,
    force: bool = False,
    check_offsets: bool = True,
) -> dict[str, SensorOutcome]:
    """Calibrate every non-reference Kinect (module docstring) and save the manifest; per
    sensor what was done. Raises only for a bad ``reference``. ``check_offsets``: each fit
    to the reference is tried at the sensor's other clock-offset candidates too
    (`_other_offsets`): a clearly better one replaces the manifest's offset, an equally
    good one with another pose refuses the sensor as ambiguous."""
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
    placed: dict[int, np.ndarray] = {ref_index: np.eye(4)}  # sensor -> to reference
    outcomes: dict[str, SensorOutcome] = {}
    pending = [i for i in range(len(names)) if i != ref_index]
    errors: dict[int, str] = {}
    fits: dict[int, Calibration] = {}
    tried: set[tuple[int, int]] = set()
    candidates: dict[str, list[int]] = {}
    if check_offsets and len(names) > 1:
        try:
            candidates = {n: [e.offset_ns for e in c]
                          for n, c in session.offset_candidates(count=4).items()}  # fmt: skip
        except KinlogError:
            candidates = {}
    new_offsets: dict[int, int] = {}
    progress = True
    while pending and progress:
        progress = False
        for b in list(pending):
            anchors = sorted(placed, key=lambda a: -int(np.count_nonzero(
                (plan.rows[a] >= 0) & (plan.rows[b] >= 0))))  # fmt: skip
            anchors.remove(ref_index)
            anchors.insert(0, ref_index)  # the reference first, then the best overlap
            for a in anchors:
                if (a, b) in tried:
                    continue
                tried.add((a, b))
                try:
                    fit = _pair(session, plan, a, b, config, views)
                except KinlogError as err:
                    errors.setdefault(b, str(err))
                    continue
                why = fit.refusal(config)
                if why is not None and candidates.get(names[b]):
                    # Refused at the current offset: another candidate may pair the
                    # right moments (a periodic motion's correlation peak was wrong).
                    current = manifest.kinects[b].clock_offset_ns
                    for offset in candidates[names[b]]:
                        if abs(offset - current) < SAME_OFFSET_NS:
                            continue
                        try:
                            alt = _pair(session, plan, a, b, config, views, offset - current)
                        except KinlogError:
                            continue
                        if alt.refusal(config) is None and (
                            why is None or alt.inliers > fit.inliers
                        ):
                            why, fit, new_offsets[b] = None, alt, offset
                if why is None and candidates.get(names[b]):
                    options = candidates[names[b]]
                    why, better, fit = _other_offsets(
                        session, plan, a, b, fit, options, config, views, new_offsets.get(b)
                    )
                    if better is not None:
                        new_offsets[b] = better
                if why is not None:
                    if a == ref_index or b not in fits:
                        errors[b], fits[b] = why, fit
                    continue
                to_ref = placed[a] @ fit.to_reference
                fits[b] = replace(fit, to_reference=to_ref, via="" if a == ref_index
                                  else names[a])  # fmt: skip
                placed[b] = to_ref
                pending.remove(b)
                progress = True
                break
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
