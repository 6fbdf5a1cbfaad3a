"""The simulated Kinect: field of view, depth noise and bias, self-occlusion by body capsules,
label swaps, body losses, drops and clocks (each failure a switch of SensorModel)."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from converters.schema import (
    INFERRED,
    NOT_TRACKED,
    TRACKED,
)
from converters.skeletons import KINECT_V2
from kinlog.errors import KinlogError
from kinlog.simulate.motion import Motion, torso_forward

J = KINECT_V2.n_joints


_IDX = {name: i for i, name in enumerate(KINECT_V2.joints)}


@dataclass(frozen=True)
class SensorModel:
    """What goes wrong in a Kinect v2 body stream: each failure a switch and its parameters.

    Defaults follow Kinect v2's specification and the errors its body tracker is known for;
    the magnitudes are ours, chosen to be typical rather than worst case.
    """

    rate_hz: float = 30.0
    """Body frame rate, Hz: Kinect v2 delivers bodies at 30 Hz."""

    field_of_view: bool = True
    """Switch: joints outside the view or range are not tracked (0); a body with fewer than
    ``detection_min_joints`` in view is not reported at all (no row; a new body id later)."""
    fov_horizontal_deg: float = 70.6
    """Horizontal field of view, degrees: the Kinect v2 depth camera's 70.6."""
    fov_vertical_deg: float = 60.0
    """Vertical field of view, degrees: the Kinect v2 depth camera's 60."""
    range_min_m: float = 0.5
    """Nearest depth tracked, m: Kinect v2 body tracking works from 0.5 m ..."""
    range_max_m: float = 4.5
    """... to 4.5 m."""
    detection_min_joints: int = 13
    """Joints that must be in view for the body to be detected at all: more than half of
    the 25, as the tracker needs most of a body to fit its model."""

    noise: bool = True
    """Switch: white noise per frame and joint, along the viewing ray and across it."""
    noise_a_m: float = 0.0015
    """Depth noise sigma(z) = a + b z^2: a, m. Kinect v2 depth noise is about 1.5 mm near
    the sensor and grows with the square of the depth (time-of-flight)."""
    noise_b_per_m: float = 0.0015
    """b of sigma(z) = a + b z^2, m per m^2: 1.5 mm/m^2 gives 15 mm at 3 m, 32 mm at 4.5 m."""
    lateral_noise_ratio: float = 0.5
    """Noise across the ray as a share of sigma(z): the image position of a joint is
    steadier than its depth."""

    bias: bool = True
    """Switch: a slow per-joint offset (Ornstein-Uhlenbeck in each camera axis), the
    tracker's systematic error that drifts as the pose and the view change."""
    bias_sigma_m: float = 0.015
    """Standard deviation of the bias per axis, m: Kinect v2 joints sit 1-3 cm off their
    anatomical place."""
    bias_tau_s: float = 10.0
    """Correlation time of the bias, s: it changes over seconds, not frames."""

    occlusion: bool = True
    """Switch: a joint hidden behind another body part (the camera's ray to it crosses a
    capsule of the other limbs or the torso) is reported inferred (1) with one of the errors
    below, chosen per occlusion episode."""
    capsule_scale: float = 1.0
    """Factor on the body capsules' radii (:data:`BODY_CAPSULES`, an adult's)."""
    occlusion_margin_m: float = 0.03
    """Only what lies at least this far in front of the joint hides it (skin over a joint
    does not)."""
    held_weight: float = 0.3
    """Relative chance that an occluded joint is held at its last tracked position."""
    drift_weight: float = 0.4
    """Relative chance that it drifts toward its parent joint (the tracker folds the limb)."""
    depth_weight: float = 0.3
    """Relative chance that it is put at the wrong depth, toward the camera along the ray
    (the tracker fits it to the occluder's surface)."""
    drift_tau_s: float = 0.5
    """Time constant of the drift toward the parent, s."""
    drift_max: float = 0.6
    """Share of the way to the parent joint the drift approaches."""
    wrong_depth_m: float = 0.15
    """Mean depth error of a wrongly placed joint, m (0.5-1.5 times this, per episode)."""

    swaps: bool = True
    """Switch: while the subject faces away from a sensor, the tracker, which assumes a
    person facing it, reports the left joints as the right ones (the whole skeleton)."""
    facing_away_deg: float = 100.0
    """The subject faces away from a sensor when the torso normal makes more than this
    angle with the horizontal direction from the subject to the sensor: a little past
    side-on, where the tracker mostly sees the back."""
    swap_probability: float = 0.9
    """Chance that a facing-away episode is mirrored (drawn per episode: the tracker keeps
    its labelling until the subject turns back)."""

    body_loss: bool = True
    """Switch: now and then the tracker loses the whole body: no rows, then a new body id."""
    body_loss_per_min: float = 1.0
    """Losses per minute and sensor (a Poisson process)."""
    body_loss_mean_s: float = 1.0
    """Mean length of a loss, s (exponential)."""

    drops: bool = True
    """Switch: single frames dropped by the PC (no row, same body id)."""
    drop_rate: float = 0.01
    """Share of frames dropped: about 1 %, as USB 3 controllers under load drop them."""

    clock_offsets: bool = True
    """Switch: every Kinect's PC clock is off the true time by a constant offset (the
    reference's is 0)."""
    clock_offset_max_s: float = 2.0
    """Offsets are uniform in +- this, s: clocks of PCs set by hand or NTP."""

    jitter: bool = True
    """Switch: timestamps scatter around the true capture times."""
    jitter_ms: float = 1.0
    """Standard deviation of the timestamp jitter, ms: USB and OS scheduling."""

    mocap_rate_hz: float = 120.0
    """Rate of the mocap source holding the true joints, Hz."""
    mocap_noise_m: float = 0.001
    """Noise of the mocap joints per axis, m: marker systems are good to about 1 mm."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value: Any = getattr(self, f.name)
            kind = {"bool": bool, "int": int}.get(str(f.type), float)
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                object.__setattr__(self, f.name, float(value))
            elif not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
                raise KinlogError(f"sensor model {f.name!r} must be {kind.__name__}, "
                                  f"not {value!r}")  # fmt: skip
            elif kind is not bool and not (
                cast(float, value) >= 0 and math.isfinite(cast(float, value))
            ):
                raise KinlogError(f"sensor model {f.name!r} must be >= 0, not {value!r}")
        if self.swap_probability > 1 or self.drop_rate >= 1 or self.rate_hz <= 0:
            raise KinlogError("sensor model: swap_probability must be <= 1, drop_rate < 1 and "
                              "rate_hz > 0")  # fmt: skip

    @classmethod
    def switches(cls) -> list[str]:
        """Names of the on/off switches, one per failure model."""
        return [f.name for f in dataclasses.fields(cls) if f.type == "bool"]

    def without(self, *failures: str) -> SensorModel:
        """This model with the named failures switched off."""
        unknown = sorted(set(failures) - set(self.switches()))
        if unknown:
            raise KinlogError(f"no failure model {unknown[0]!r}; known: "
                              f"{', '.join(self.switches())}")  # fmt: skip
        return dataclasses.replace(self, **dict.fromkeys(failures, False))

    def only(self, *failures: str) -> SensorModel:
        """This model with every failure off except the named ones."""
        return self.without(*(s for s in self.switches() if s not in failures))

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> SensorModel:
        """A model from field values (unknown keys refused), defaults for the rest."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(doc) - names)
        if unknown:
            raise KinlogError(f"unknown sensor model key(s): {', '.join(unknown)}")
        return cls(**doc)


# Body capsules (bone, radius in m) for self-occlusion: torso, flanks, head and limbs of an
# adult; the first three are the trunk.
BODY_CAPSULES: tuple[tuple[str, str, float], ...] = (
    ("SpineBase", "SpineShoulder", 0.12), ("ShoulderLeft", "HipLeft", 0.07),
    ("ShoulderRight", "HipRight", 0.07), ("Neck", "Head", 0.10),
    *((f"{a}{s}", f"{b}{s}", r) for s in ("Left", "Right") for a, b, r in (
        ("Shoulder", "Elbow", 0.05), ("Elbow", "Wrist", 0.04), ("Wrist", "HandTip", 0.04),
        ("Hip", "Knee", 0.075), ("Knee", "Ankle", 0.055), ("Ankle", "Foot", 0.045),
    )),
)  # fmt: skip


_TRUNK_CAPSULES = 3


# Joints inside the trunk: the camera places them from the trunk's surface it sees.
_TRUNK_JOINTS = ("SpineBase", "SpineMid", "SpineShoulder", "Neck")


_CAPSULE_A = np.array([_IDX[a] for a, _, _ in BODY_CAPSULES])


_CAPSULE_B = np.array([_IDX[b] for _, b, _ in BODY_CAPSULES])


_CAPSULE_R = np.array([r for _, _, r in BODY_CAPSULES])


def _never_hides() -> np.ndarray:
    """``(J, C)``: capsule c never hides joint j when j is an end of c or one bone from an
    end (a limb does not hide the joints it bends at), or j is a trunk joint and c a trunk
    capsule. Capsules a joint lies inside are excluded per frame."""
    near = np.eye(J, dtype=bool)
    for a, b in KINECT_V2.bones:
        near[a, b] = near[b, a] = True
    mask = near[:, _CAPSULE_A] | near[:, _CAPSULE_B]
    mask[[_IDX[j] for j in _TRUNK_JOINTS], :_TRUNK_CAPSULES] = True
    return mask


_NEVER_HIDES = _never_hides()


OCCLUSION_CHUNK = 256  # frames tested at once: (chunk, 25, 16) arrays, cache-sized


# Drift target of an inferred joint: its parent (SpineBase, the root, drifts to SpineMid).
_DRIFT_TO = np.array([dict((c, p) for p, c in KINECT_V2.bones).get(j, _IDX["SpineMid"])
                      for j in range(J)])  # fmt: skip


_MIRROR = np.arange(J)


# One random stream per failure (with the seed and the sensor index), so the draws of one
# failure do not depend on which others are on.
_STREAMS = {name: i for i, name in enumerate(
    ("noise", "bias", "occlusion", "swaps", "body_loss", "drops", "clock", "jitter", "body_id",
     "mocap"))}  # fmt: skip


@dataclass
class SensorRun:
    """One Kinect's simulated stream over its capture slots (n frames at 30 Hz), with the
    truth behind it. Rows are written for the ``present`` slots only."""

    name: str
    offset_ns: int  # device clock minus true time
    true_ns: np.ndarray  # (n,) true capture time
    device_ns: np.ndarray  # (n,) the device's timestamp
    positions: np.ndarray  # (n, J, 3) reported, camera frame (labels as reported)
    tracking: np.ndarray  # (n, J) uint8, as reported
    body_id: np.ndarray  # (n,) int64
    in_view: np.ndarray  # (n, J) bool, per true joint
    occluded: np.ndarray  # (n, J) bool, per true joint, in view or not
    facing_away: np.ndarray  # (n,) bool
    swapped: np.ndarray  # (n,) bool
    body_lost: np.ndarray  # (n,) bool: a whole-body loss (not the field of view)
    detected: np.ndarray  # (n,) bool: enough joints in view to find the body
    dropped: np.ndarray  # (n,) bool
    present: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.present = self.detected & ~self.body_lost & ~self.dropped


def _rng(seed: int, sensor: int, stream: str) -> np.random.Generator:
    return np.random.default_rng([seed, sensor, _STREAMS[stream]])


def in_view(camera: np.ndarray, model: SensorModel) -> np.ndarray:
    """``(n, J)``: joints ``(n, J, 3)`` (camera frame) inside the view cone and depth range."""
    if not model.field_of_view:
        return np.ones(camera.shape[:2], dtype=bool)
    x, y, z = camera[..., 0], camera[..., 1], camera[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = ((np.abs(x / z) <= np.tan(np.radians(model.fov_horizontal_deg / 2)))
                  & (np.abs(y / z) <= np.tan(np.radians(model.fov_vertical_deg / 2))))  # fmt: skip
    return inside & (z >= model.range_min_m) & (z <= model.range_max_m)


def _ray_capsule_distance2(qq: np.ndarray, qa: np.ndarray, qd: np.ndarray, aa: np.ndarray,
                           ad: np.ndarray, dd: np.ndarray) -> np.ndarray:  # fmt: skip
    """Squared distance between the segments [0, q] (camera to joint) and [a, a + d] (a
    capsule's axis), from their dot products (qq = q.q, qa = q.a, ...), broadcast.

    Ericson, Real-Time Collision Detection (2005), 5.1.9, with the closest points' distance
    expanded into the same dot products, so no 3-vector array of (frames, joints, capsules)
    is ever formed."""
    denom = qq * dd - qd * qd
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12, np.clip((qa * dd - qd * ad) / denom, 0, 1), 0.0)
        t = (qd * s - ad) / dd
        s = np.where(t < 0, np.clip(qa / qq, 0, 1),
                     np.where(t > 1, np.clip((qd + qa) / qq, 0, 1), s))  # fmt: skip
    t = np.clip(t, 0, 1)
    return s * s * qq - 2 * s * qa - 2 * s * t * qd + aa + 2 * t * ad + t * t * dd


def occluded_joints(camera: np.ndarray, model: SensorModel) -> np.ndarray:
    """``(n, J)``: joints ``(n, J, 3)`` (camera frame, camera at the origin) whose viewing ray
    passes through a body capsule at least ``occlusion_margin_m`` in front of them, other
    than the capsules that never hide them or that they lie inside. Vectorised over frames,
    joints and capsules: two batched matrix products per chunk of frames, then elementwise."""
    out = np.zeros(camera.shape[:2], dtype=bool)
    if not model.occlusion:
        return out
    radius2 = (_CAPSULE_R * model.capsule_scale) ** 2
    for start in range(0, len(camera), OCCLUSION_CHUNK):
        p = camera[start : start + OCCLUSION_CHUNK]
        a = p[:, _CAPSULE_A]
        d = p[:, _CAPSULE_B] - a  # (m, C, 3)
        pa, pd = p @ a.transpose(0, 2, 1), p @ d.transpose(0, 2, 1)  # (m, J, C)
        aa, ad = np.einsum("mci,mci->mc", a, a)[:, None], np.einsum("mci,mci->mc", a, d)[:, None]
        dd = np.maximum(np.einsum("mci,mci->mc", d, d), 1e-12)[:, None]
        pp = np.einsum("mji,mji->mj", p, p)[..., None]
        # The ray stops occlusion_margin_m short of the joint: q = shrink p.
        shrink = np.maximum(1 - model.occlusion_margin_m / np.sqrt(pp), 0)
        ray = _ray_capsule_distance2(shrink * shrink * pp, shrink * pa, shrink * pd, aa, ad, dd)
        along = np.clip((pd - ad) / dd, 0, 1)
        inside = pp - 2 * pa + aa - 2 * along * (pd - ad) + along * along * dd < radius2
        out[start : start + len(p)] = ((ray < radius2) & ~inside & ~_NEVER_HIDES).any(axis=2)
    return out


def run_starts(mask: np.ndarray) -> np.ndarray:
    """For each True of ``mask`` (frames on axis 0), the frame its run of Trues began; -1
    where False. Episodes of a failure draw their random choices at that frame."""
    frames = np.arange(len(mask)).reshape(-1, *([1] * (mask.ndim - 1)))
    begins = mask & ~np.concatenate([np.zeros_like(mask[:1]), mask[:-1]])
    latest = np.maximum.accumulate(np.where(begins, frames, -1), axis=0)
    return np.where(mask, latest, -1)


def ornstein_uhlenbeck(rng: np.random.Generator, shape: tuple[int, ...], sigma: float,
                       tau_frames: float) -> np.ndarray:  # fmt: skip
    """A stationary OU process (AR(1)) of std ``sigma`` along axis 0, in closed form:
    x_k = phi^k sum_j phi^-j w_j, a block at a time so phi^-k stays finite."""
    phi = np.exp(-1.0 / max(tau_frames, 1e-9))
    w = rng.normal(0.0, sigma * np.sqrt(1 - phi * phi), shape)
    w[0] = rng.normal(0.0, sigma, shape[1:])
    out = np.empty(shape)
    block = max(1, int(300 * tau_frames))  # phi^-block <= e^300
    carry = np.zeros(shape[1:])
    for start in range(0, shape[0], block):
        k = np.arange(min(block, shape[0] - start)).reshape(-1, *([1] * (len(shape) - 1)))
        seg = np.cumsum(w[start : start + len(k)] * phi ** (-k), axis=0)
        out[start : start + len(k)] = phi ** (k + 1) * carry + phi**k * seg
        carry = out[start + len(k) - 1]
    return out


def measurement_noise(camera: np.ndarray, model: SensorModel,
                      rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """``(n, J, 3)`` noise: sigma(z) = a + b z^2 along the viewing ray, ``lateral_noise_ratio``
    times that across it."""
    ray = camera / np.linalg.norm(camera, axis=-1, keepdims=True)
    sigma = model.noise_a_m + model.noise_b_per_m * camera[..., 2:3] ** 2
    lateral = rng.normal(0.0, 1.0, camera.shape)
    lateral -= np.sum(lateral * ray, -1, keepdims=True) * ray
    along = rng.normal(0.0, 1.0, (*camera.shape[:2], 1)) * ray
    return sigma * (along + model.lateral_noise_ratio * lateral)


def inferred_guess(measured: np.ndarray, occluded: np.ndarray, model: SensorModel,
                   rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """``measured (n, J, 3)`` with each occluded joint replaced by the tracker's guess: held
    at its last position, drifting toward its parent, or at the wrong depth. The error and
    its size are drawn per occlusion episode (at its first frame); only the occluded entries
    are computed."""
    draws, sizes = rng.random(occluded.shape), rng.uniform(0.5, 1.5, occluded.shape)
    frames, joints = np.nonzero(occluded)
    at = run_starts(occluded)[frames, joints]
    weights = np.array([model.held_weight, model.drift_weight, model.depth_weight])
    mode = np.searchsorted(np.cumsum(weights) / max(weights.sum(), 1e-12), draws[at, joints],
                           side="right").clip(0, 2)  # fmt: skip
    mode[(mode == 0) & (at == 0)] = 1  # nothing to hold before the first frame: drift
    point = measured[frames, joints]
    held = measured[np.maximum(at - 1, 0), joints]
    elapsed = (frames - at) / model.rate_hz
    share = model.drift_max * (1 - np.exp(-elapsed / max(model.drift_tau_s, 1e-9)))
    drift = point + share[:, None] * (measured[frames, _DRIFT_TO[joints]] - point)
    ray = point / np.linalg.norm(point, axis=-1, keepdims=True)
    depth = point - (sizes[at, joints] * model.wrong_depth_m)[:, None] * ray
    out = measured.copy()
    out[frames, joints] = np.choose(mode[:, None], [held, drift, depth])
    return out


def facing_away(world: np.ndarray, camera_position: np.ndarray,
                model: SensorModel) -> np.ndarray:  # fmt: skip
    """``(n,)``: the torso normal is more than ``facing_away_deg`` from the horizontal
    direction to the sensor."""
    to_sensor = camera_position - world[:, _IDX["SpineBase"]]
    to_sensor[:, 1] = 0.0
    to_sensor /= np.linalg.norm(to_sensor, axis=-1, keepdims=True)
    cosine = np.sum(torso_forward(world) * to_sensor, axis=-1)
    return cosine < np.cos(np.radians(model.facing_away_deg))


def body_losses(n: int, model: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """``(n,)`` frames inside a whole-body loss: Poisson starts, exponential lengths."""
    lost = np.zeros(n + 1, dtype=np.int64)
    if model.body_loss and n:
        events = rng.poisson(model.body_loss_per_min * n / model.rate_hz / 60)
        starts = rng.integers(0, n, events)
        lengths = np.maximum(1, rng.exponential(model.body_loss_mean_s * model.rate_hz, events))
        np.add.at(lost, starts, 1)
        np.add.at(lost, np.minimum(starts + lengths.astype(int), n), -1)
    return np.cumsum(lost)[:n] > 0


def simulate_sensor(motion: Motion, pose: np.ndarray, index: int, model: SensorModel,
                    seed: int, reference: bool) -> SensorRun:  # fmt: skip
    """One Kinect's view of ``motion`` from ``pose`` (camera to world)."""
    n = int(np.floor(motion.duration_s * model.rate_hz)) + 1
    true_s = np.arange(n) / model.rate_hz
    world = motion.sample(true_s)
    camera = (world - pose[:3, 3]) @ pose[:3, :3]
    visible = in_view(camera, model)
    occluded = occluded_joints(camera, model)
    measured = camera.copy()
    if model.noise:
        measured += measurement_noise(camera, model, _rng(seed, index, "noise"))
    if model.bias:
        tau_frames = model.bias_tau_s * model.rate_hz
        measured += ornstein_uhlenbeck(_rng(seed, index, "bias"), camera.shape,
                                       model.bias_sigma_m, tau_frames)  # fmt: skip
    hidden = occluded & visible
    measured = inferred_guess(measured, hidden, model, _rng(seed, index, "occlusion"))
    tracking = np.where(visible, np.where(hidden, INFERRED, TRACKED), NOT_TRACKED)
    away = facing_away(world, pose[:3, 3], model)
    swapped = _swap_labels(measured, tracking, away, model, _rng(seed, index, "swaps"))
    detected = visible.sum(axis=1) >= (model.detection_min_joints if model.field_of_view else 0)
    lost = body_losses(n, model, _rng(seed, index, "body_loss"))
    dropped = (_rng(seed, index, "drops").random(n) < model.drop_rate) & model.drops
    true_ns = np.round(true_s * 1e9).astype(np.int64)
    offset_ns, device_ns = _device_clock(true_ns, model, seed, index, reference)
    return SensorRun(
        name=f"kinect{index + 1}", offset_ns=offset_ns, true_ns=true_ns, device_ns=device_ns,
        positions=measured, tracking=tracking.astype(np.uint8),
        body_id=_body_ids(detected & ~lost, seed, index), in_view=visible, occluded=occluded,
        facing_away=away, swapped=swapped, body_lost=lost, detected=detected, dropped=dropped,
    )  # fmt: skip


def _swap_labels(measured: np.ndarray, tracking: np.ndarray, away: np.ndarray,
                 model: SensorModel, rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """Mirror the left/right labels (in place) of the facing-away episodes drawn to be
    swapped; returns the swapped frames."""
    draws = rng.random(len(away))[np.maximum(run_starts(away), 0)]
    swapped = away & (draws < model.swap_probability) & model.swaps
    measured[swapped] = measured[swapped][:, _MIRROR]
    tracking[swapped] = tracking[swapped][:, _MIRROR]
    return swapped


def _device_clock(true_ns: np.ndarray, model: SensorModel, seed: int, index: int,
                  reference: bool) -> tuple[int, np.ndarray]:  # fmt: skip
    """The device clock's offset (ns, 0 for the reference) and its jittered timestamps."""
    offset_ns = 0
    if model.clock_offsets and not reference:
        limit = model.clock_offset_max_s
        offset_ns = round(_rng(seed, index, "clock").uniform(-limit, limit) * 1e9)
    device_ns = true_ns + offset_ns
    if model.jitter:
        jitter = _rng(seed, index, "jitter").normal(0.0, model.jitter_ms * 1e6, len(true_ns))
        device_ns += np.round(jitter).astype(np.int64)
    return offset_ns, device_ns


def _body_ids(tracked: np.ndarray, seed: int, index: int) -> np.ndarray:
    """A Kinect-like 64-bit body id per frame, a new one each time the body is found again."""
    first = 72057594037927936 + int(_rng(seed, index, "body_id").integers(1, 1 << 20)) * 16
    found = tracked & ~np.r_[False, tracked[:-1]]
    return first + np.cumsum(found) - 1


def load_model(path: Path) -> SensorModel:
    """A sensor model TOML: ``SensorModel`` fields at top level or under ``[sensor_model]``."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise KinlogError(f"{path}: cannot read sensor model: {err}") from err
    try:
        return SensorModel.from_dict(doc.get("sensor_model", doc))
    except (KinlogError, TypeError) as err:
        raise KinlogError(f"{path}: {err}") from err
