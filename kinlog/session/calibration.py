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
   residual exceeds ``3 x`` the median the second time.

The result goes into the manifest's ``to_global`` with residuals per sensor and per joint.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from converters.schema import TRACKED
from converters.skeletons import SkeletonModel
from kinlog.errors import KinlogError

if TYPE_CHECKING:
    from kinlog.session.directory import Session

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
    min_frames: int = 10
    """Least inlier frames for a usable calibration."""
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
        }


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
) -> Calibration:
    """Fit ``other`` (frames, J, 3) onto ``reference`` over joints tracked in both (``both``,
    frames x J); see the module docstring for the steps."""
    usable = both.sum(axis=1) >= config.min_joints
    ref, oth, mask = reference[usable], other[usable], both[usable]
    if len(ref) < config.min_frames:
        raise KinlogError(
            f"only {len(ref)} frames where both sensors track at least "
            f"{config.min_joints} joints; need {config.min_frames}"
        )
    src = np.where(mask[..., None], oth, np.nan)
    dst = np.where(mask[..., None], ref, np.nan)
    best = _ransac(src, dst, mask, config)
    mirrored = _opposite_facing(best, src, dst, skeleton)
    keep = _inlier_frames(best, src, dst, config) & ~mirrored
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
    return Calibration(
        transform,
        float(np.nanmedian(residual)),
        int(keep.sum()),
        len(ref),
        int(mirrored.sum()),
        per_joint,
    )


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


def calibrate_session(
    session: Session, reference: str | None = None, config: CalibrationConfig | None = None
) -> dict[str, Calibration]:
    """Every Kinect's transform to ``reference`` (default: the manifest's), from the sync
    grid's paired frames in each sensor's own frame; saves the manifest with the new
    reference, ``to_global`` and calibration residuals."""
    config = config or CalibrationConfig()
    manifest = session.manifest
    reference = reference or manifest.reference
    if reference not in [s.name for s in manifest.kinects]:
        raise KinlogError(f"--reference {reference!r} is not a kinect of the session")
    manifest = replace(manifest, reference=reference)
    session.manifest = manifest
    plan = session.plan()
    views = {v.spec.name: v for v in session.sensors()}
    ref_index = [s.name for s in manifest.kinects].index(reference)
    results = {}
    for s, spec in enumerate(manifest.kinects):
        if spec.name == reference:
            continue
        both = np.flatnonzero((plan.rows[ref_index] >= 0) & (plan.rows[s] >= 0))
        both = (
            both[np.linspace(0, len(both) - 1, min(len(both), MAX_FRAMES)).astype(int)]
            if len(both)
            else both
        )
        ref_pos, ref_track = views[reference].gather(plan.rows[ref_index, both], local=True)
        pos, track = views[spec.name].gather(plan.rows[s, both], local=True)
        try:
            results[spec.name] = calibrate_pair(
                ref_pos,
                pos,
                tracked_pairs(ref_track, track, session.skeleton),
                session.skeleton,
                config,
            )
        except KinlogError as err:
            raise KinlogError(f"calibrating {spec.name} to {reference}: {err}") from err
    for spec in manifest.kinects:
        fit = results.get(spec.name)
        manifest = manifest.with_source(
            replace(
                spec,
                to_global=np.eye(4) if fit is None else fit.to_reference,
                calibration={} if fit is None else {"method": "skeleton", **fit.to_dict()},
            )
        )
    manifest.save(session.directory)
    session.manifest = manifest
    return results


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
