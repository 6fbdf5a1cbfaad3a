"""Every constant of the fusion method (METHOD.md) as one validated, serialisable config."""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

from fusion.errors import FusionError

MotionModel = Literal["constant_velocity", "position"]
"""Per-joint state model: ``constant_velocity`` ([p, v] per axis) or ``position`` (p only)."""

BoneLengthSource = Literal["sensors", "fused", "fused_median"]
"""Where skeleton-aware coasting learns each bone's length: ``sensors`` (a robust running mean
of the sensors' own lengths), ``fused`` (a robust running mean of the fused measurements'
lengths) or ``fused_median`` (their online median)."""
BONE_LENGTH_SOURCES: tuple[BoneLengthSource, ...] = typing.get_args(BoneLengthSource)
"""The values of `BoneLengthSource`, in the order the kernel numbers them."""


@dataclass(frozen=True, slots=True)
class FusionConfig:
    """The constants of the fusion method, each with its unit and why it has its default.

    The class defaults are the ``default`` preset. Construction checks types (an int is accepted
    for a float and stored as a float) and ranges, and raises `FusionError`. TOML load/save is not
    here: ``to_dict``/``from_dict`` are the whole serialisation interface.
    """

    motion_model: MotionModel = "constant_velocity"
    """State model of every joint. ``constant_velocity``: state [p, v] per axis,
    F = [[1, dt], [0, 1]], continuous white-noise acceleration (METHOD.md "Motion model").
    ``position``: state p only, F = 1, a random walk, the paper-faithful reading of "the state
    vector is only 75"."""

    q_accel: float = 1.0
    """Spectral density of the white-noise acceleration of the constant-velocity model, m^2/s^3:
    Q = q_accel [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis. Why 1: sqrt(q_accel dt) is the order
    of the velocity change over one interval (Bar-Shalom, Li & Kirubarajan 2001, on this
    model), and 1 m^2/s^3 gives 0.18 m/s per 33 ms frame, accelerations of about 5 m/s^2,
    typical of knees, elbows and torso in walking and reaching (wrists and ankles peak higher,
    the spine lower). A starting point; tuning on simulated data is a later step."""

    q_position: float = 0.03
    """Rate of the random walk of the position model, m^2/s: Q = q_position dt per axis (METHOD.md's
    Q = q I with q = q_position dt), a rate so that a dropped frame, a wider dt, widens Q. Why
    0.03: a joint at 1 m/s moves 3.3 cm in a 33 ms frame, and (0.033 m)^2 / (1/30 s) = 0.033."""

    theta_f: float = 0.06
    """Motion-vote threshold, m: an observation farther than this from the joint's previous
    estimate votes "moved" (METHOD.md 4.2 step 1). 0.06 m is METHOD.md's default; the paper's
    value was lost."""

    r0: float = 0.03**2
    """Base measurement variance per axis, m^2: the noise of an observation fully likely under the
    prediction (METHOD.md 4.1). (0.03 m)^2, METHOD.md's default, about Kinect v2 joint noise."""

    l_min: float = 1e-6
    """Floor of the normalised likelihood, in (0, 1]: caps the noise at r0 / l_min so that it, and
    its inverse, the fusion weight, stay finite and non-zero however far an observation lies.
    1e-6 caps it at 1e6 r0 = 900 m^2, a weight too small to matter."""

    discontinuity_gain: float = 1.0
    """Factor on the noise of a discontinuous observation (a "moved" vote in a slow joint, a
    "still" vote in a fast one), dimensionless: its noise becomes this times the largest likelihood
    noise among the joint's observations (METHOD.md 4.2 step 3). 1 is the paper's rule."""

    consensus_scoring: bool = True
    """Re-score the agreeing observations of a fast joint around their own mean instead of the
    lagging prediction (METHOD.md 4.2 step 4). On in ``default``; off in ``paper``, which is
    silent here, and scoring them against the prediction makes every fast joint lag."""

    inferred_gain: float = 4.0
    """Factor on the final noise of an observation the Kinect reports as inferred, applied after
    the vote rules, dimensionless (METHOD.md "Kinect tracking state"). 4 in ``default``: an
    inferred joint is a guess, worth a quarter of the weight (twice the standard deviation) of a
    tracked one; 1 in ``paper``, which does not distinguish them."""

    initial_position_variance: float = 0.03**2
    """Position variance per axis of a joint (re)initialised from its observations, m^2. Default
    r0: the start is as uncertain as one observation."""

    initial_velocity_variance: float = 1.0
    """Velocity variance per axis of a (re)initialised joint, (m/s)^2, constant-velocity model
    only: the joint starts at rest, give or take 1 m/s, the order of a limb's everyday speed."""

    reinit_after_s: float = 0.5
    """A joint no sensor has observed for longer than this, s, is re-initialised from its next
    observations instead of updated. Why 0.5: a constant-velocity prediction carried half a second
    at 1 m/s is 50 cm off, far beyond theta_f, so its votes and likelihoods would mean nothing."""

    nominal_dt_s: float = 1 / 30
    """Frame interval, s, used only where none can be measured: the first frame, or a timestamp
    that does not advance (dt <= 0). Otherwise dt is measured, so dropped frames widen it. 1/30 s
    is the Kinect v2 rate."""

    swap_correction: bool = True
    """Relabel the left/right joints of a sensor that sees the body's back (METHOD.md "Left/right
    swaps"): per sensor and frame, keep whichever labelling, as reported or mirrored, is likelier
    under the prediction, and where both are equally likely the mirrored one exactly when the
    predicted torso faces away from the sensor. On in ``default``; off in ``paper``, which assumes
    every Kinect sees the front. Needs the rig's `fusion.SensorGeometry`."""

    adaptive_theta: bool = True
    """Raise the motion-vote threshold of each observation to ``adaptive_theta_k`` times the depth
    noise at its distance, when that is above ``theta_f`` (METHOD.md "Left/right swaps and the vote
    threshold"): a still joint far from a sensor should not vote "moved" on depth noise alone. On
    in ``default``; off in ``paper``. Needs the rig's `fusion.SensorGeometry`."""

    restart_facing: bool = True
    """With swap correction, decide the labelling of each sensor at a restart (torso not
    fresh, so no prediction to score against) from the facing observed in that frame
    (docs/method.md "Facing at a restart"): which way the feet point from the ankles, else the
    majority of the sensors' torso normals; a sensor behind it is relabelled. Without it a body
    restarting while sensors see its back starts mirrored, and swap correction, which follows
    the prediction, keeps it so. On in ``default``; off in ``paper``. Needs the rig."""

    facing_feet_min_m: float = 0.05
    """Length the summed foot-minus-ankle vectors (across the up direction) must reach for the
    feet to decide the facing at a restart, m. 0.05: one foot seen by one sensor is about
    0.1 m; less means the feet were not seen (or point up), and the torso normals decide."""

    facing_recovery_frames: int = 5
    """With restart facing, frames in a row the feet must show the body facing against the
    predicted torso before the track is taken as mirrored and every left/right pair's state
    exchanged (facing recovery), frames. 5 (1/6 s): a foot mistracked for a frame or two does
    not flip a body; a body mirrored since a restart seen only from behind is put right within
    0.2 s of the first frame its feet are seen."""

    depth_noise_a: float = 0.01
    """Constant term of the depth noise model sigma(z) = a + b z^2, m: the standard deviation of a
    Kinect joint's position along the sensor's axis at close range. [ours] 1 cm, the jitter of a
    Kinect v2 joint near the sensor; to be tuned on recordings."""

    depth_noise_b: float = 0.001
    """Quadratic term of the depth noise model sigma(z) = a + b z^2, 1/m: depth error grows with
    the square of the distance (structured light and time of flight alike). [ours] 1 mm/m^2 gives
    sigma = 1.9 cm at 3 m and 3.0 cm at 4.5 m, which puts k sigma(z) on theta_f = 6 cm at 3.2 m:
    METHOD.md's simulated study found theta_f sitting near the depth noise at 3-4.5 m."""

    adaptive_theta_k: float = 3.0
    """Factor k of the adaptive vote threshold max(theta_f, k sigma(z)), dimensionless. [ours] 3:
    a still joint's observation lies more than three depth standard deviations off in 0.3 % of
    frames, so depth noise alone rarely votes "moved"."""

    gate_probability: float = 0.99
    """Probability mass inside the ``gated`` baseline's innovation gate, in (0, 1): an observation
    is accepted when its squared Mahalanobis distance from the prediction is within the 3-dof
    chi-square quantile of this probability (11.34 for 0.99), so a correct observation is
    rejected in 1 % of frames. 0.99 is the usual choice of gating trackers (Masse et al.)."""

    gated_reinit_frames: int = 5
    """The ``gated`` baseline re-initialises a joint from its observations after this many
    consecutive frames in which it was observed and the gate accepted none, frames. Why 5 (1/6 s
    at 30 Hz): with a 0.99 gate, five frames in a row of every correct observation rejected has
    probability 1e-10 even for a joint seen by one sensor, so it means the track is lost."""

    gated_q_accel: float = 1.0
    """``q_accel`` of the ``gated`` baseline, m^2/s^3: its own, because with hard gating the
    process noise decides what the gate lets in (METHOD.md: tune each method's q on its own).
    Default the fusion step's, until tuned."""

    gated_q_position: float = 0.03
    """``q_position`` of the ``gated`` baseline with the position model, m^2/s; see
    ``gated_q_accel``. Default the fusion step's, until tuned."""

    confidence_weight_tracked: float = 1.0
    """Weight of a tracked observation in the ``confidence_average`` baseline, dimensionless
    (METHOD.md baselines: 1.0)."""

    confidence_weight_inferred: float = 0.25
    """Weight of an inferred observation in the ``confidence_average`` baseline, dimensionless
    (METHOD.md baselines: 0.25)."""

    adaptive_process_noise: bool = True
    """Adapt each joint's ``q_accel`` to its motion from its normalised innovation squared
    (docs/method.md "Adaptive process noise"): after each update, NIS = ||z - x-||^2 /
    (3 (P- + R0)), R0 the fused noise had every observation been fully likely, is smoothed
    with ``adaptive_q_smoothing`` and q is multiplied by it (at most ``adaptive_q_max_step``
    either way per frame) within [``adaptive_q_min``, ``adaptive_q_max``]: a joint whose
    innovations exceed what its q predicts gets a larger q, a quiet one a smaller. On in
    ``default`` (the shipped q_accel = 1 loses a 6 m/s sprint, 500 over-smooths nothing but
    jitters slow motion); off in ``paper``. Constant-velocity model only."""

    adaptive_q_start: float = 300.0
    """q_accel of a joint's first prediction with adaptive process noise, m^2/s^3 (kept across
    restarts, adapted from then on). 300: a body first seen mid-sprint is followed from its
    first frames (the CMU sprint is lost with 1), and a slow one brings it down within a few
    frames."""

    adaptive_q_min: float = 10.0
    """Lower bound of the adapted q_accel, m^2/s^3. 10: sqrt(q dt) = 0.6 m/s of velocity change
    per frame, enough that a joint at rest is not left behind by its first movement while q
    climbs; on simulated slow motions (cross_arms) it costs under 3 % against q = 1."""

    adaptive_q_max: float = 2000.0
    """Upper bound of the adapted q_accel, m^2/s^3. 2000: sqrt(q dt) = 8 m/s of velocity change
    per 33 ms frame, beyond a kick's or a punch's, so the bound only stops a runaway."""

    adaptive_q_smoothing: float = 0.3
    """Weight of the newest NIS in its exponential smoothing, in (0, 1]. 0.3: a time constant of
    about 3 frames, short enough to follow the onset of a sprint within 0.1 s, long enough that
    one noisy frame does not move q by its whole NIS."""

    adaptive_q_max_step: float = 2.0
    """Largest factor q_accel changes by in one frame, >= 1. 2: from 1 to 500 in 9 frames
    (0.3 s), and a single outlier frame moves q by at most a factor 2."""

    adaptive_q_target_nis: float = 0.1
    """The smoothed NIS the adaptation drives q towards, > 0: q *= nis / target. 1 would be
    right if the sensors' noise were r0; but r0 = (3 cm)^2 is deliberately conservative (it
    also covers calibration error and the likelihood rules' scale), while a tracked Kinect
    joint jitters by about 1 cm, so a filter with a well-chosen q sees NIS near
    (1 cm / 3 cm)^2 = 0.1. On the simulated motions 0.1 keeps q within 4 % of each motion's best
    fixed q; 1 leaves q near its floor and lags fast motion."""

    track_recovery: bool = True
    """Restart a joint whose sensors agree among themselves but none with the prediction for
    ``recovery_frames`` frames in a row (docs/method.md "Track recovery"): at least two
    observations, each within ``recovery_agreement_m`` of their mean, and every d2 above
    ``recovery_d2``. The filter's own scores cannot bring such a joint back (every observation
    gets the floored likelihood, the update barely moves it). On in ``default``; off in
    ``paper``."""

    recovery_d2: float = 25.0
    """d2 above which an observation disagrees with the prediction for track recovery. 25: the
    3-dof chi-square tail beyond it is 1.6e-5, and its likelihood exp(-12.5) = 4e-6 is near
    the floor l_min, where the likelihood noise no longer tells observations apart."""

    recovery_agreement_m: float = 0.1
    """Largest distance of an observation from the mean of the joint's observations for the
    sensors to agree among themselves, m. 0.1: three times Kinect joint noise (3 cm) plus
    calibration error, below the 0.3-0.6 m of a mislabelled or mistracked joint."""

    recovery_frames: int = 3
    """Frames in a row of agreement among the sensors against the prediction before the joint
    restarts. 3 (0.1 s at 30 Hz): one or two frames happen at the onset of a fast movement,
    which adaptive process noise catches up with; three mean the track is lost."""

    skeleton_coasting: bool = True
    """Keep an unobserved joint to the body (docs/method.md "Skeleton-aware coasting"): its
    velocity decays with time constant ``coast_velocity_time_s``, it is put at the running
    median of its bone length from its parent, and past ``coast_horizon_s`` without an
    observation its estimate is NaN (not tracked) instead of extrapolated. Needs the rig's
    bones for the bone length (`fusion.SensorGeometry.bones`); the decay and the horizon act
    without. On in ``default``; off in ``paper``."""

    coast_velocity_time_s: float = 0.1
    """Time constant of the velocity decay of an unobserved joint, s: v *= exp(-dt / this)
    per frame. 0.1: a hand that drops out stops within about 0.3 s instead of flying off at
    its last speed; a limb seldom keeps one velocity longer."""

    coast_horizon_s: float = 0.3
    """Longest time an unobserved joint is predicted, s; beyond it its estimate is NaN.
    0.3: with the decay the prediction moves at most v 0.1 s from where it was lost, and a
    limb turns around within about this."""

    bone_length_source: BoneLengthSource = "sensors"
    """What each bone's length L is learned from (docs/method.md "Bone lengths"), and so what
    coasting and the bone projection keep it at. ``sensors``: every frame, the distance of its
    two joints in each sensor that tracks both (state 2, after swap correction), each
    sensor's own skeleton, which a body tracker fitting a body model keeps nearly rigid;
    ``fused``: the distance of the two fused measurements; both into a running mean corrected
    for the spread of the lengths (``bone_length_memory_frames``, ``bone_length_clip_m``,
    ``bone_length_warmup_frames``). ``fused_median``: the online median of the fused
    lengths, step ``bone_median_step_m`` (coasting's rule before the projection).
    ``sensors`` in ``default``: on the real dual Azure take the fused lengths mix the two
    sensors' fits (the fused hand 1 cm longer than either sensor's), so the projected bones
    vary by 0.10 cm (std, mean over bones) from ``sensors``, 0.13 cm from ``fused`` (three
    hand bones above the steadier sensor's own) and 0.57 cm from ``fused_median``, whose L
    wanders with the fused lengths; on the simulations (issue #18's set) the mean error is
    1.51 cm with ``sensors``, 1.49 cm with ``fused`` and 1.58 cm with ``fused_median``,
    against 1.61 cm without projection."""

    bone_median_step_m: float = 0.002
    """Step of the online (stochastic-approximation) median of a bone's length with
    ``bone_length_source = "fused_median"``, m per frame in which both its joints were fused:
    the estimate moves this far towards each new length. 2 mm: it follows a 10 cm error in 50
    frames (under 2 s) and jitters by about the step."""

    bone_length_memory_frames: float = 300.0
    """Frames the running mean of a bone's length (and of its spread) averages over once it has
    that many, >= 1 (``sensors`` and ``fused``): at the n-th frame the gain is
    max(1 / n, 1 / this). 300 (10 s at 30 Hz): a sensor's length jitters by about 0.5 cm, so
    the estimate's own jitter is about 0.5 cm / sqrt(600) = 0.02 cm, and it follows a
    different body within half a minute."""

    bone_length_clip_m: float = 0.1
    """Largest deviation of one length from the running mean that counts in full, m (a larger
    one counts as this much, in the mean and in the spread: a Huber-type robust mean). 0.1 m:
    a mistracked limb is off by more, while the simulated Kinect's lengths scatter by 2-3 cm
    (noise and slow bias on both joints), which a clip at 3 cm under-counted: the spread
    correction fell short and the mean error rose from 1.50 to 1.52 cm."""

    bone_length_warmup_frames: int = 10
    """First frames of a bone whose deviations are not clipped, frames: the plain mean of the
    first lengths, so a bad first frame is averaged out instead of dragged along at
    ``bone_length_clip_m`` a frame."""

    bone_constraint: bool = False
    """With skeleton-aware coasting, also pull every *observed* joint towards its learned bone
    length from its parent after its update (docs/method.md "Bone-length constraint"), a
    fraction ``bone_constraint_weight`` of the way: the mean only, the parent never moves.
    Superseded by ``bone_projection``; off in every preset."""

    bone_constraint_weight: float = 0.5
    """Fraction of the way an observed joint is moved towards its bone length, in (0, 1]."""

    bone_projection: bool = True
    """With skeleton-aware coasting, project the fused skeleton onto its bone lengths after the
    update, every frame (docs/method.md "Bone-length projection"; Simon & Chia's estimate
    projection for equality constraints): each bone in turn, root to leaves, moves its two
    joints along the bone towards length L, in the metric of their posterior covariances, so
    each moves in proportion to its position variance (a well-determined parent less than a
    noisy child) and its velocity by pv / pp times that; ``bone_projection_sweeps`` such
    sweeps, then one pass with the parents held, which leaves every bone at exactly L. The
    smoothed track (``smoothed``) is projected the same way after smoothing. On by default,
    so in ``default`` (on the real dual Azure take the fused bones' length std falls from 0.61
    to 0.10 cm, below either sensor's 0.52 and 0.50 cm, bone by bone; on the simulations the
    mean error from 1.61 to 1.51 cm); it acts only with skeleton-aware coasting, so never in
    ``paper``. Not a preset switch: a config turns it off for ``default`` too."""

    bone_projection_feedback: bool = False
    """With bone projection, whether the projected estimate replaces the filter's state (true)
    or is only published while the filter runs on unconstrained (false: Simon & Chia's
    estimate projection, the innovations and the adaptive q as without it). False in
    ``default``: the two give the same rigidity and error (1.52 against 1.52 cm on the
    simulations, jitter 4.33 against 4.36 m/s^2 on the real take), and the smoothed track
    of the projected output is better (1.43 against 1.44 cm)."""

    bone_projection_sweeps: int = 2
    """Covariance-weighted sweeps over the bones before the final pass with the parents held,
    >= 0. Each is a Newton step on |d|^2 = L^2 per bone, and the corrections of the bones that
    meet at a joint settle between them over the sweeps. 2: mean simulated error 1.51 cm,
    against 1.53 (1), 1.50 (3), 1.50 (10) and 1.69 (0: the whole correction on the
    children); each sweep costs about 3 % of the kernel's frames/s."""

    def __post_init__(self) -> None:
        for name, hint in _FIELD_TYPES.items():
            object.__setattr__(self, name, _checked_type(name, hint, getattr(self, name)))
        _check_ranges(self)

    @classmethod
    def preset(cls, name: str) -> FusionConfig:
        """The named preset of METHOD.md's presets table: ``default`` or ``paper``."""
        return cls().with_preset(name)

    def with_preset(self, name: str) -> FusionConfig:
        """This config with the switches of preset ``name`` (METHOD.md's presets table: motion
        model, consensus scoring, inferred gain, swap correction, adaptive theta); every other
        constant is kept, so one tuned config serves every preset."""
        try:
            switches = PRESET_SWITCHES[name]
        except KeyError as err:
            known = ", ".join(PRESET_SWITCHES)
            raise FusionError(f"unknown fusion preset {name!r}; known: {known}") from err
        return dataclasses.replace(self, **switches)

    def to_dict(self) -> dict[str, Any]:
        """Every field by name, plain Python values (str, float, int, bool): TOML- and
        JSON-ready."""
        return {name: getattr(self, name) for name in _FIELD_TYPES}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FusionConfig:
        """The config ``data`` describes; missing keys take the class defaults (``default``).

        Raises `FusionError` on a key that is not a field (a typo must not be silently ignored),
        a value of the wrong type, or a value out of range."""
        if not isinstance(data, Mapping):
            raise FusionError(f"fusion config must be a mapping, not {type(data).__name__}")
        unknown = sorted(set(data) - set(_FIELD_TYPES))
        if unknown:
            raise FusionError(
                f"unknown fusion config key(s): {', '.join(map(str, unknown))}; "
                f"known: {', '.join(_FIELD_TYPES)}"
            )
        return cls(**data)


def _checked_type(name: str, hint: Any, value: Any) -> Any:
    """``value`` if it fits field ``name`` of type ``hint`` (ints widened to float for a float
    field), else raise."""
    if hint is bool:
        if isinstance(value, bool):
            return value
        expected = "a bool"
    elif hint is int:
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            return int(value)
        expected = "an integer"
    elif hint is float:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
        expected = "a number"
    else:
        allowed = typing.get_args(hint)
        if isinstance(value, str) and value in allowed:
            return value
        expected = "one of " + ", ".join(repr(a) for a in allowed)
    raise FusionError(f"fusion config {name!r} must be {expected}, not {value!r}")


_POSITIVE = (
    "q_accel",
    "q_position",
    "theta_f",
    "r0",
    "discontinuity_gain",
    "inferred_gain",
    "initial_position_variance",
    "initial_velocity_variance",
    "reinit_after_s",
    "nominal_dt_s",
    "adaptive_theta_k",
    "facing_feet_min_m",
    "facing_recovery_frames",
    "gated_reinit_frames",
    "gated_q_accel",
    "gated_q_position",
    "confidence_weight_tracked",
    "adaptive_q_start",
    "adaptive_q_min",
    "adaptive_q_max",
    "adaptive_q_max_step",
    "adaptive_q_target_nis",
    "recovery_d2",
    "recovery_agreement_m",
    "recovery_frames",
    "coast_velocity_time_s",
    "coast_horizon_s",
    "bone_median_step_m",
    "bone_constraint_weight",
    "bone_length_memory_frames",
    "bone_length_clip_m",
)


_NON_NEGATIVE = (
    "depth_noise_a",
    "depth_noise_b",
    "confidence_weight_inferred",
    "bone_projection_sweeps",
    "bone_length_warmup_frames",
)


def _check_ranges(config: FusionConfig) -> None:
    """Raise `FusionError` for the first value outside its range: every number finite, these
    positive, l_min in (0, 1], the gate probability in (0, 1), those non-negative."""
    for name, value in config.to_dict().items():
        if isinstance(value, float) and not math.isfinite(value):
            raise FusionError(f"fusion config {name!r} must be finite, not {value!r}")
    for name in _POSITIVE:
        if getattr(config, name) <= 0:
            raise FusionError(f"fusion config {name!r} must be > 0, not {getattr(config, name)!r}")
    if not 0 < config.l_min <= 1:
        raise FusionError(f"fusion config 'l_min' must be in (0, 1], not {config.l_min!r}")
    if not 0 < config.gate_probability < 1:
        raise FusionError(
            f"fusion config 'gate_probability' must be in (0, 1), not {config.gate_probability!r}"
        )
    if not 0 < config.adaptive_q_smoothing <= 1:
        raise FusionError("fusion config 'adaptive_q_smoothing' must be in (0, 1]")
    if config.adaptive_q_max_step < 1:
        raise FusionError("fusion config 'adaptive_q_max_step' must be >= 1")
    if config.bone_length_memory_frames < 1:
        raise FusionError("fusion config 'bone_length_memory_frames' must be >= 1")
    if config.adaptive_q_min > config.adaptive_q_max:
        raise FusionError("fusion config 'adaptive_q_min' must not exceed 'adaptive_q_max'")
    for name in _NON_NEGATIVE:
        if getattr(config, name) < 0:
            raise FusionError(f"fusion config {name!r} must be >= 0, not {getattr(config, name)!r}")


_FIELD_TYPES: dict[str, Any] = {
    f.name: typing.get_type_hints(FusionConfig)[f.name] for f in dataclasses.fields(FusionConfig)
}

PRESET_SWITCHES: Mapping[str, Mapping[str, Any]] = MappingProxyType(
    {
        "default": MappingProxyType(
            {
                "motion_model": "constant_velocity",
                "consensus_scoring": True,
                "inferred_gain": 4.0,
                "swap_correction": True,
                "adaptive_theta": True,
                "restart_facing": True,
                "adaptive_process_noise": True,
                "track_recovery": True,
                "skeleton_coasting": True,
            }
        ),
        "paper": MappingProxyType(
            {
                "motion_model": "position",
                "consensus_scoring": False,
                "inferred_gain": 1.0,
                "swap_correction": False,
                "adaptive_theta": False,
                "restart_facing": False,
                "adaptive_process_noise": False,
                "track_recovery": False,
                "skeleton_coasting": False,
            }
        ),
    }
)
"""The switches METHOD.md's presets table sets, by preset name."""

PRESETS: Mapping[str, FusionConfig] = MappingProxyType(
    {name: FusionConfig.preset(name) for name in PRESET_SWITCHES}
)
"""The presets with every other constant at its default."""
