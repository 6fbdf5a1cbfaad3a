"""The fusion kernel: every method of docs/method.md as numba-compiled loops over frames,
sensors and joints, in the method's order.

One module on purpose: numba's on-disk cache (``cache=True``) checks the source file of each
compiled function, not of the functions it calls, so a kernel split over files could load a
stale machine-code copy of a callee after an edit. Here, any edit recompiles everything.

Floating point. Every function is compiled with three of LLVM's fast-math flags, `FAST_MATH`:
``contract`` (a*b + c as one fused multiply-add), ``arcp`` (x / y as x * (1 / y)) and ``nsz``
(the sign of a zero ignored). They change values in the last bits only (over 3000 frames of
the benchmark recording: identical decisions, relative differences under 2e-10 against the
strict build) and give the ``default`` kernel about 5-10 % more frames/s. The flags that
would assume no NaN or infinity (``nnan``, ``ninf``, numba's ``fastmath=True``) are not used:
NaN marks every missing value here, and ``math.isfinite`` tests must keep working.

Threads. The block kernels and the smoother (``@njit(..., nogil=True)``) release the GIL while
they run: `Session.run` fuses the next block in a background thread while its caller works
on this one.

Conventions. Nopython mode throughout (no object mode), in fixed types: float64 coordinates,
int64 times in ns, uint8 tracking states, bool masks. The inputs come in a
`fusion.block.FrameBlock`, the outputs go to a `fusion.block.BlockResult` (frame ``k`` of the
block to row ``o = first + k``), the filter state lives in a `fusion.block.FilterState` the
caller keeps between blocks, the rig in a `fusion.block.Rig` and the constants in a
`fusion.block.KernelParams`, ``cfg``: all are NamedTuples, read by field name. Per joint and axis
the state is [p, v] (constant velocity) or p (position model), and the three axes share one
covariance, kept as its entries pp, pv, vv (pv = vv = 0 with the position model), exactly
(docs/method.md, "State model").

Reading order: the equations (clock, Kalman predict / update / restart, observation, likelihood
noise, vote and its threshold, discontinuity, inferred gain, swap correction), then
``fusion_frame``, the proposed method frame by frame in its order (consensus and fusion are
written out there), then the baselines, the entry points Python calls (``run_*``) and the RTS
smoother.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
from numba import njit

from fusion.block import BlockResult, FilterState, FrameBlock, KernelParams, Rig

if TYPE_CHECKING:
    from fusion.block import History

_Function = TypeVar("_Function", bound=Callable[..., object])
FAST_MATH = {"contract", "arcp", "nsz"}
"""The fast-math flags of every kernel function (see the module docstring: no nnan / ninf)."""
_EQUATION_OPTIONS: dict[str, Any] = {"_nrt": False, "fastmath": FAST_MATH}


def equation(function: _Function) -> _Function:
    """``numba.njit(cache=True)`` for the functions below the block kernels: nopython mode,
    machine code cached on disk, the `FAST_MATH` flags, and no reference counting (numba's
    ``_nrt=False``). These functions neither allocate nor return arrays, so the arrays they are
    handed stay owned by the caller; without it, each call would pay two atomic operations per
    array argument, more than the arithmetic of most of them."""
    return cast(_Function, njit(cache=True, **_EQUATION_OPTIONS)(function))


NAN = math.nan
INFERRED = 1
"""The Kinect tracking state of an inferred joint; 0 is not tracked, 2 and above tracked."""
TRACKED = 2


# ---------------------------------------------------------------------------------------------
# Time: the measured interval, and which joints have a prediction worth scoring against.


@equation
def measured_dt(clock: np.ndarray, t_ns: int, nominal_dt_s: float) -> float:
    """dt = (t - t_prev) 1e-9 s, measured so a dropped frame widens it; the nominal interval on
    the first frame or when the timestamp does not advance. ``clock`` is [ticked, t_prev]."""
    started, last = clock[0], clock[1]
    clock[0], clock[1] = 1, t_ns
    if started == 0 or t_ns <= last:
        return nominal_dt_s
    return float((t_ns - last) * 1e-9)


@equation
def is_fresh(last_seen_ns: int, t_ns: int, reinit_after_ns: int) -> bool:
    """A joint observed within ``reinit_after_s`` has a prediction to score against; one never
    seen, or unseen longer, is due for (re)initialisation when observed."""
    return last_seen_ns >= t_ns - reinit_after_ns


# ---------------------------------------------------------------------------------------------
# Kalman filter of one joint: predict, update with the fused measurement, restart, estimate.


@equation
def predict(state: FilterState, j: int, dt: float, cfg: KernelParams) -> None:
    """x- = F x, P- = F P F^T + Q over ``dt``.

    Constant velocity, per axis F = [[1, dt], [0, 1]], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]:
    p += dt v; pp += 2 dt pv + dt^2 vv + q dt^3/3; pv += dt vv + q dt^2/2; vv += q dt.
    Position model: F = 1, Q = q_position dt: pp += q_position dt. With adaptive process noise
    q is the joint's own (``state.q``), else ``q_accel``."""
    if cfg.constant_velocity:
        q = state.q[j] if cfg.adaptive_process_noise else cfg.q_accel
        for a in range(3):
            state.position[j, a] += dt * state.velocity[j, a]
        pp, pv, vv = state.pp[j], state.pv[j], state.vv[j]
        state.pp[j] = (pp + 2.0 * dt * pv + dt * dt * vv) + q * (dt**3 / 3)
        state.pv[j] = (pv + dt * vv) + q * (dt * dt / 2)
        state.vv[j] = vv + q * dt
    else:
        state.pp[j] += cfg.q_position * dt


@equation
def update(
    state: FilterState, j: int, information: float, weighted_sum: np.ndarray, cfg: KernelParams
) -> None:
    """The Kalman update with the fused measurement z = b / W, R = 1 / W, written in W and b.

    Constant velocity: K = [pp, pv] / (pp + R) = [pp, pv] W / (1 + pp W), x += K (z - p) =
    [pp, pv] (b - W p) / (1 + pp W); P = (I - K H) P- gives pp / (1 + pp W), pv / (1 + pp W),
    vv - pv^2 W / (1 + pp W). Position model: K = pp W / (1 + pp W), pp = pp / (1 + pp W)."""
    pp, pv = state.pp[j], state.pv[j]
    if cfg.constant_velocity:
        denominator = 1.0 + pp * information
        gain_p, gain_v = pp / denominator, pv / denominator
        for a in range(3):
            residual = weighted_sum[a] - information * state.position[j, a]
            state.position[j, a] += gain_p * residual
            state.velocity[j, a] += gain_v * residual
        state.vv[j] -= gain_v * pv * information
        state.pp[j], state.pv[j] = gain_p, gain_v
    else:
        scale = 1.0 / (1.0 + pp * information)
        for a in range(3):
            residual = weighted_sum[a] - information * state.position[j, a]
            state.position[j, a] += (pp * scale) * residual
        state.pp[j] = pp * scale


@equation
def restart(state: FilterState, j: int, position: np.ndarray, cfg: KernelParams) -> None:
    """(Re)initialise joint ``j`` at ``position``, at rest, with the initial variances."""
    for a in range(3):
        state.position[j, a] = position[a]
        state.velocity[j, a] = 0.0
    state.pp[j] = cfg.initial_position_variance
    state.pv[j] = 0.0
    state.vv[j] = cfg.initial_velocity_variance if cfg.constant_velocity else 0.0


@equation
def publish_estimate(
    state: FilterState, j: int, out: BlockResult, o: int, cfg: KernelParams
) -> None:
    """Write joint ``j``'s posterior into frame ``o`` of ``out``: NaN while the joint was never
    observed, and NaN for what the position model does not have (velocity, vv, pv)."""
    known = state.initialised[j]
    has_velocity = known and cfg.constant_velocity
    for a in range(3):
        out.position[o, j, a] = state.position[j, a] if known else NAN
        out.velocity[o, j, a] = state.velocity[j, a] if has_velocity else NAN
    out.position_variance[o, j] = state.pp[j] if known else NAN
    out.velocity_variance[o, j] = state.vv[j] if has_velocity else NAN
    out.position_velocity_covariance[o, j] = state.pv[j] if has_velocity else NAN


@equation
def configured_q(cfg: KernelParams) -> float:
    """The fixed process noise of the model: ``q_accel`` (constant velocity) or
    ``q_position``."""
    return cfg.q_accel if cfg.constant_velocity else cfg.q_position


# ---------------------------------------------------------------------------------------------
# Adaptive process noise, track recovery, skeleton-aware coasting (docs/method.md).


@equation
def adapt_process_noise(
    state: FilterState, j: int, innovation: np.ndarray, predicted_pp: float,
    nominal_information: float, cfg: KernelParams,
) -> None:  # fmt: skip
    """After an update: NIS = ||y||^2 / (3 (P-_pos + R0)), y the innovation, R0 = 1 /
    ``nominal_information`` the fused noise had every observation been fully likely; smoothed,
    nis = (1 - a) nis + a NIS; q *= clip(nis / target, 1 / step, step), within
    [q_min, q_max]."""
    y2 = innovation[0] ** 2 + innovation[1] ** 2 + innovation[2] ** 2
    nis = y2 / (3.0 * (predicted_pp + 1.0 / nominal_information))
    alpha = cfg.adaptive_q_smoothing
    state.nis[j] = (1.0 - alpha) * state.nis[j] + alpha * nis
    step = cfg.adaptive_q_max_step
    factor = min(max(state.nis[j] / cfg.adaptive_q_target_nis, 1.0 / step), step)
    state.q[j] = min(max(state.q[j] * factor, cfg.adaptive_q_min), cfg.adaptive_q_max)


@equation
def sensors_disagree(
    z: np.ndarray, observed: np.ndarray, d2: np.ndarray, j: int, cfg: KernelParams
) -> bool:
    """Track recovery's test of one frame: joint ``j`` has at least two observations, each
    within ``recovery_agreement_m`` of their mean, and every one's d2 (against the prediction)
    above ``recovery_d2``."""
    count = 0
    mean_x = mean_y = mean_z = 0.0
    for s in range(observed.shape[0]):
        if observed[s, j]:
            if not d2[s, j] > cfg.recovery_d2:
                return False
            count += 1
            mean_x += z[s, j, 0]
            mean_y += z[s, j, 1]
            mean_z += z[s, j, 2]
    if count < 2:
        return False
    mean_x, mean_y, mean_z = mean_x / count, mean_y / count, mean_z / count
    limit = cfg.recovery_agreement_m * cfg.recovery_agreement_m
    for s in range(observed.shape[0]):
        if observed[s, j]:
            dx, dy, dz = z[s, j, 0] - mean_x, z[s, j, 1] - mean_y, z[s, j, 2] - mean_z
            if dx * dx + dy * dy + dz * dz > limit:
                return False
    return True


@equation
def learn_bone(state: FilterState, j: int, length: float, cfg: KernelParams) -> None:
    """The online median of joint ``j``'s bone: the first length as it is, then a step of
    ``bone_median_step_m`` towards each new one (stochastic approximation of the median)."""
    if not math.isfinite(state.bone_length[j]):
        state.bone_length[j] = length
    elif length > state.bone_length[j]:
        state.bone_length[j] += cfg.bone_median_step_m
    elif length < state.bone_length[j]:
        state.bone_length[j] -= cfg.bone_median_step_m


@equation
def fold_bone(
    state: FilterState, j: int, count: int, total: float, deviation: float, squares: float,
    cfg: KernelParams,
) -> None:  # fmt: skip
    """Fold one frame's ``count`` lengths l of joint ``j``'s bone into its learned length: their
    ``total``, and the sums of their deviations e = l - m from the running mean m and of e^2
    (each e clipped to +-``bone_length_clip_m`` past the warm-up; see `learn_bone_lengths`).
    At the bone's n-th frame: m = total / count at n = 1, else m += max(1 / n, 1 / memory)
    mean(e); the spread v = 0 at n = 1, else v += max(1 / (n - 1), 1 / memory)
    (mean(e^2) - v); the length L = sqrt(max(m^2 - 2 v, m^2 / 4)). Why: noise n on the two
    joints lengthens a bone on average, E|d + n|^2 = L^2 + E|n|^2, and with isotropic noise
    E|n|^2 is three times the variance of the length itself, so L^2 = E l^2 - 3 var(l) =
    m^2 - 2 v (a small-noise approximation, kept from shortening the mean by over half)."""
    state.bone_samples[j] += 1
    n = state.bone_samples[j]
    if n == 1:
        state.bone_mean[j] = total / count
        state.bone_spread[j] = 0.0
    else:
        state.bone_mean[j] += max(1.0 / n, cfg.bone_length_min_gain) * (deviation / count)
        gain = max(1.0 / (n - 1), cfg.bone_length_min_gain)
        state.bone_spread[j] += gain * (squares / count - state.bone_spread[j])
    m = state.bone_mean[j]
    state.bone_length[j] = math.sqrt(max(m * m - 2.0 * state.bone_spread[j], 0.25 * m * m))


@equation
def learn_bone_lengths(
    state: FilterState, rig: Rig, z: np.ndarray, observed: np.ndarray, tracking: np.ndarray,
    fused: np.ndarray, cfg: KernelParams,
) -> None:  # fmt: skip
    """This frame's lengths of every bone into its learned length (docs/method.md "Bone
    lengths"), one call per frame. ``sensors``: |z_j - z_parent| of every sensor that tracks
    both joints (state 2 and above; ``z``, ``observed`` and ``tracking`` as relabelled),
    ``fused``: the fused measurements' distance (``fused`` (J, 3), NaN where unseen), each
    into `fold_bone` with its deviation e = l - m from the running mean m (none before the
    first frame), clipped to +-``bone_length_clip_m`` once the bone has
    ``bone_length_warmup_frames`` frames; ``fused_median``: that distance into the online
    median (`learn_bone`)."""
    clip = cfg.bone_length_clip_m
    for j in range(rig.parent.shape[0]):
        parent = rig.parent[j]
        if parent < 0:
            continue
        known = state.bone_samples[j] > 0
        clipped = state.bone_samples[j] >= cfg.bone_length_warmup_frames
        mean = state.bone_mean[j]
        count = 0
        total = deviation = squares = 0.0
        for s in range(observed.shape[0] if cfg.bone_length_source == 0 else 1):
            if cfg.bone_length_source == 0:
                if not (
                    observed[s, j]
                    and observed[s, parent]
                    and tracking[s, j] >= TRACKED
                    and tracking[s, parent] >= TRACKED
                ):
                    continue
                length = math.sqrt(squared_distance(z[s, j], z[s, parent]))
            else:
                length = math.sqrt(squared_distance(fused[j], fused[parent]))
                if not math.isfinite(length):
                    continue
                if cfg.bone_length_source == 2:
                    learn_bone(state, j, length, cfg)
                    continue
            count += 1
            total += length
            if known:
                e = length - mean
                if clipped:
                    e = min(max(e, -clip), clip)
                deviation += e
                squares += e * e
        if count > 0:
            fold_bone(state, j, count, total, deviation, squares, cfg)


@equation
def project_bones(
    position: np.ndarray, velocity: np.ndarray, pp: np.ndarray, pv: np.ndarray,
    active: np.ndarray, bone_length: np.ndarray, share: np.ndarray, gain: np.ndarray,
    chain: np.ndarray, rig: Rig, cfg: KernelParams,
) -> None:  # fmt: skip
    """Project the skeleton onto its bone lengths in place (docs/method.md "Bone-length
    projection"): per bone, child c and parent p both ``active`` with a learned length L,
    root to leaves, the estimate projection of Simon & Chia for the one constraint
    |x_c - x_p|^2 = L^2 linearised at the estimate, in the metric P^-1 of the two joints'
    (independent, per-axis isotropic) covariances: with d = x_c - x_p, r = |d| and the
    correction e = (L^2 - r^2) / (2 r^2) d, the child moves by s e, the parent by
    -(1 - s) e, s = pp_c / (pp_c + pp_p), and each one's velocity by pv / pp times its move
    (the velocity rows of P D^T). ``bone_projection_sweeps`` such sweeps, then one with the
    parent held (s = 1) and the exact e = (L / r - 1) d, which leaves every bone at exactly
    L. ``share``, ``gain`` and ``chain`` (J,) are scratch, filled once per frame (P is left
    as it is): the projected bones in order (their child joints) with their s, and pv / pp
    of each joint."""
    n_joints = position.shape[0]
    for c in range(n_joints):
        gain[c] = pv[c] / pp[c] if cfg.constant_velocity and active[c] else 0.0
    n_bones = 0
    for i in range(n_joints):
        c = rig.order[i]
        p = rig.parent[c]
        if p >= 0 and active[c] and active[p] and math.isfinite(bone_length[c]):
            share[n_bones] = pp[c] / (pp[c] + pp[p])
            chain[n_bones] = c
            n_bones += 1
    sweeps = cfg.bone_projection_sweeps
    for sweep in range(sweeps + 1):
        for b in range(n_bones):
            c = chain[b]
            p = rig.parent[c]
            dx = position[c, 0] - position[p, 0]
            dy = position[c, 1] - position[p, 1]
            dz = position[c, 2] - position[p, 2]
            squared = dx * dx + dy * dy + dz * dz
            if squared == 0.0:
                continue
            length = bone_length[c]
            if sweep == sweeps:
                s = 1.0
                scale = length / math.sqrt(squared) - 1.0
            else:
                s = share[b]
                scale = (length * length - squared) / (2.0 * squared)
            child, held = s * scale, (1.0 - s) * scale
            position[c, 0] += child * dx
            position[c, 1] += child * dy
            position[c, 2] += child * dz
            position[p, 0] -= held * dx
            position[p, 1] -= held * dy
            position[p, 2] -= held * dz
            if cfg.constant_velocity:
                child *= gain[c]
                held *= gain[p]
                velocity[c, 0] += child * dx
                velocity[c, 1] += child * dy
                velocity[c, 2] += child * dz
                velocity[p, 0] -= held * dx
                velocity[p, 1] -= held * dy
                velocity[p, 2] -= held * dz


@equation
def coast(state: FilterState, j: int, parent: int, dt: float, cfg: KernelParams) -> None:
    """An unobserved joint kept to the body: velocity (and its covariance) decayed by
    f = exp(-dt / coast_velocity_time_s), v *= f, pv *= f, vv *= f^2 (the linear map
    diag(1, f) of the state); then, with a parent and a learned bone length L, the position
    put at distance L from the parent's estimate along the predicted direction."""
    if cfg.constant_velocity:
        f = math.exp(-dt / cfg.coast_velocity_time_s)
        for a in range(3):
            state.velocity[j, a] *= f
        state.pv[j] *= f
        state.vv[j] *= f * f
    constrain_bone(state, j, parent, 1.0)


@equation
def constrain_bone(state: FilterState, j: int, parent: int, weight: float) -> None:
    """Move joint ``j``'s position a fraction ``weight`` of the way to distance L (its learned
    bone length) from its parent's estimate, along the line through both; nothing without a
    parent, an estimate of it, or L."""
    if parent < 0 or not state.initialised[parent] or not math.isfinite(state.bone_length[j]):
        return
    dx = state.position[j, 0] - state.position[parent, 0]
    dy = state.position[j, 1] - state.position[parent, 1]
    dz = state.position[j, 2] - state.position[parent, 2]
    distance = math.sqrt(dx * dx + dy * dy + dz * dz)
    if distance > 0.0:
        scale = 1.0 + weight * (state.bone_length[j] / distance - 1.0)
        state.position[j, 0] = state.position[parent, 0] + dx * scale
        state.position[j, 1] = state.position[parent, 1] + dy * scale
        state.position[j, 2] = state.position[parent, 2] + dz * scale


@equation
def sight(state: FilterState, j: int, seen: bool, fresh: bool, t_ns: int) -> bool:
    """Record whether joint ``j`` is ``seen`` at ``t_ns``; return whether it is due for
    (re)initialisation: seen now and not ``fresh``."""
    if seen:
        state.last_seen_ns[j] = t_ns
        state.initialised[j] = True
    return seen and not fresh


# ---------------------------------------------------------------------------------------------
# The observation: which entries are observations, and distances.


@equation
def is_observation(frames: FrameBlock, k: int, s: int, j: int) -> bool:
    """An entry is an observation when valid, tracked at all (state not 0) and finite."""
    if not frames.valid[k, s, j] or frames.tracking_state[k, s, j] == 0:
        return False
    p = frames.positions[k, s, j]
    return math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])


@equation
def squared_distance(a: np.ndarray, b: np.ndarray) -> float:
    """||a - b||^2 of two 3-vectors."""
    x, y, z = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return float(x * x + y * y + z * z)


# ---------------------------------------------------------------------------------------------
# The noise rules (docs/method.md "Likelihood noise", "Motion vote", ...).


@equation
def mahalanobis_d2(z: np.ndarray, centre: np.ndarray, innovation_variance: float) -> float:
    """d2 = ||z - c||^2 / (P-_pos + r0): the squared Mahalanobis distance under the isotropic
    innovation covariance S = (P-_pos + r0) I3."""
    return squared_distance(z, centre) / innovation_variance


@equation
def likelihood(d2: float) -> float:
    """The normalised likelihood l = exp(-d2 / 2), in (0, 1]."""
    return math.exp(-0.5 * d2)


@equation
def likelihood_noise(l: float, cfg: KernelParams) -> float:  # noqa: E741
    """r = r0 / max(l, l_min): the less likely the observation, the noisier."""
    return cfg.r0 / max(l, cfg.l_min)


@equation
def motion_vote(moved2: float, theta: float) -> int:
    """+1 moved when the observation is farther than theta from the previous estimate (its
    squared distance ``moved2`` above theta^2), else -1 still."""
    return 1 if moved2 > theta * theta else -1


@equation
def vote_threshold(z: np.ndarray, s: int, rig: Rig, cfg: KernelParams) -> float:
    """theta_f, or with adaptive theta max(theta_f, k sigma(z)), sigma(z) = a + b z^2 the depth
    noise at the observation's depth z along sensor ``s``'s axis."""
    if not cfg.adaptive_theta:
        return cfg.theta_f
    depth = 0.0
    for a in range(3):
        depth += (z[a] - rig.sensor_positions[s, a]) * rig.sensor_axes[s, a]
    sigma = cfg.depth_noise_a + cfg.depth_noise_b * depth * depth
    return max(cfg.theta_f, cfg.adaptive_theta_k * sigma)


@equation
def discontinuity_noise(worst: float, cfg: KernelParams) -> float:
    """A discontinuous observation (moved in a slow joint, still in a fast one) takes the
    joint's largest likelihood noise times ``discontinuity_gain``."""
    return worst * cfg.discontinuity_gain


@equation
def inferred_noise(noise: float, tracking_state: int, cfg: KernelParams) -> float:
    """An inferred observation's final noise is multiplied by ``inferred_gain``."""
    return noise * cfg.inferred_gain if tracking_state == INFERRED else noise


# ---------------------------------------------------------------------------------------------
# Swap correction (docs/method.md "Swap correction").


@equation
def facing_away(predicted: np.ndarray, torso: np.ndarray, sensor: np.ndarray) -> bool:
    """The predicted torso faces away from ``sensor``: with left = ls - rs + lh - rh and
    up = ls + rs - lh - rh (twice the mean shoulder-and-hip line and the hips-to-shoulders
    line), the facing is left x up (right-handed), and the direction from the torso centre
    c = (ls + rs + lh + rh) / 4 to the sensor has a negative component along it."""
    ls, rs, lh, rh = (
        predicted[torso[0]],
        predicted[torso[1]],
        predicted[torso[2]],
        predicted[torso[3]],
    )
    left_x, left_y, left_z = (
        ls[0] - rs[0] + lh[0] - rh[0],
        ls[1] - rs[1] + lh[1] - rh[1],
        ls[2] - rs[2] + lh[2] - rh[2],
    )
    up_x, up_y, up_z = (
        ls[0] + rs[0] - lh[0] - rh[0],
        ls[1] + rs[1] - lh[1] - rh[1],
        ls[2] + rs[2] - lh[2] - rh[2],
    )
    to_x = sensor[0] - (ls[0] + rs[0] + lh[0] + rh[0]) / 4
    to_y = sensor[1] - (ls[1] + rs[1] + lh[1] + rh[1]) / 4
    to_z = sensor[2] - (ls[2] + rs[2] + lh[2] + rh[2]) / 4
    normal_x = left_y * up_z - left_z * up_y
    normal_y = left_z * up_x - left_x * up_z
    normal_z = left_x * up_y - left_y * up_x
    return bool(normal_x * to_x + normal_y * to_y + normal_z * to_z < 0.0)


@equation
def swap_decision(
    frames: FrameBlock,
    k: int,
    s: int,
    observed: np.ndarray,
    fresh: np.ndarray,
    state: FilterState,
    rig: Rig,
    facing: np.ndarray,
    cfg: KernelParams,
) -> bool:
    """Relabel sensor ``s``'s left/right joints: score each labelling of its paired
    observations by sum min(d2, -2 ln l_min) under the prediction (the negative log of the
    floored likelihood, doubled: lower is likelier), counting a joint only if it and its mirror
    are fresh, and keep the likelier; on a tie, relabel exactly when the predicted torso (all
    four joints fresh) faces away from the sensor, or, with ``restart_facing`` and a torso
    not fresh (the body restarts), when the sensor is behind the facing observed in this frame
    (``facing``, from `observed_facing`)."""
    as_reported = relabelled = 0.0
    cap = cfg.likelihood_cap
    for j in range(observed.shape[1]):
        m = rig.mirror[j]
        if m == j or not observed[s, j] or not (fresh[j] and fresh[m]):
            continue
        z = frames.positions[k, s, j]
        own = mahalanobis_d2(z, state.position[j], state.pp[j] + cfg.r0)
        other = mahalanobis_d2(z, state.position[m], state.pp[m] + cfg.r0)
        as_reported += min(own, cap)
        relabelled += min(other, cap)
    if relabelled != as_reported:
        return relabelled < as_reported
    for t in range(4):
        if not fresh[rig.torso[t]]:
            return cfg.restart_facing and behind_observed_facing(facing, rig.sensor_positions[s])
    return facing_away(state.position, rig.torso, rig.sensor_positions[s])


@equation
def observed_facing(
    frames: FrameBlock, k: int, reported: np.ndarray, rig: Rig, facing: np.ndarray,
    cfg: KernelParams,
) -> None:  # fmt: skip
    """The body's facing from this frame's observations alone, by cues no mislabelling can
    flip, into ``facing`` = [found, forward (3), centre (3)]: up = sum of (shoulders - hips)
    over every sensor that sees all four torso joints (a left/right swap leaves the sum of both
    sides as it is), centre the mean of those torso joints; forward the sum over sensors and
    feet of foot - ankle (a swap relabels a foot with its own ankle) with its component along
    up removed, when its length reaches ``facing_feet_min_m``; else the majority of the
    sensors' own torso normals (left x up as each reports it, each normalised: a sensor that
    sees the back reports the mirror normal, so the front views must outnumber it)."""
    ux = uy = uz = cx = cy = cz = 0.0
    fx = fy = fz = nx = ny = nz = 0.0
    views = 0
    ls, rs, lh, rh = rig.torso[0], rig.torso[1], rig.torso[2], rig.torso[3]
    for s in range(reported.shape[0]):
        if reported[s, ls] and reported[s, rs] and reported[s, lh] and reported[s, rh]:
            p = frames.positions[k, s]
            views += 1
            sx = p[ls, 0] + p[rs, 0] - p[lh, 0] - p[rh, 0]
            sy = p[ls, 1] + p[rs, 1] - p[lh, 1] - p[rh, 1]
            sz = p[ls, 2] + p[rs, 2] - p[lh, 2] - p[rh, 2]
            ux, uy, uz = ux + sx, uy + sy, uz + sz
            cx += (p[ls, 0] + p[rs, 0] + p[lh, 0] + p[rh, 0]) / 4
            cy += (p[ls, 1] + p[rs, 1] + p[lh, 1] + p[rh, 1]) / 4
            cz += (p[ls, 2] + p[rs, 2] + p[lh, 2] + p[rh, 2]) / 4
            lx = p[ls, 0] - p[rs, 0] + p[lh, 0] - p[rh, 0]
            ly = p[ls, 1] - p[rs, 1] + p[lh, 1] - p[rh, 1]
            lz = p[ls, 2] - p[rs, 2] + p[lh, 2] - p[rh, 2]
            mx, my, mz = ly * sz - lz * sy, lz * sx - lx * sz, lx * sy - ly * sx
            norm = math.sqrt(mx * mx + my * my + mz * mz)
            if norm > 0.0:
                nx, ny, nz = nx + mx / norm, ny + my / norm, nz + mz / norm
        for f in range(rig.feet.shape[0]):
            ankle, foot = rig.feet[f, 0], rig.feet[f, 1]
            if reported[s, ankle] and reported[s, foot]:
                fx += frames.positions[k, s, foot, 0] - frames.positions[k, s, ankle, 0]
                fy += frames.positions[k, s, foot, 1] - frames.positions[k, s, ankle, 1]
                fz += frames.positions[k, s, foot, 2] - frames.positions[k, s, ankle, 2]
    up = math.sqrt(ux * ux + uy * uy + uz * uz)
    facing[0] = 0.0
    if views == 0 or up == 0.0:
        return
    ux, uy, uz = ux / up, uy / up, uz / up
    along = fx * ux + fy * uy + fz * uz
    fx, fy, fz = fx - along * ux, fy - along * uy, fz - along * uz
    facing[0] = 2.0  # the feet decide
    if math.sqrt(fx * fx + fy * fy + fz * fz) < cfg.facing_feet_min_m:
        fx, fy, fz = nx, ny, nz
        facing[0] = 1.0  # the torso normals decide
    facing[1], facing[2], facing[3] = fx, fy, fz
    facing[4], facing[5], facing[6] = cx / views, cy / views, cz / views


@equation
def mirror_recovery(state: FilterState, facing: np.ndarray, fresh: np.ndarray, rig: Rig,
                    cfg: KernelParams) -> bool:  # fmt: skip
    """Facing recovery: count the frames in a row in which the feet show a facing (``facing``
    decided by the feet) opposite to the predicted torso's normal (all four torso joints
    fresh); at ``facing_recovery_frames`` the state is mirrored: exchange the filter state of
    every left/right pair, and return True."""
    if facing[0] != 2.0:
        return False
    for t in range(4):
        if not fresh[rig.torso[t]]:
            state.mirrored[0] = 0
            return False
    p = state.position
    ls, rs, lh, rh = rig.torso[0], rig.torso[1], rig.torso[2], rig.torso[3]
    left = facing[1:4]
    dot = 0.0
    lx = p[ls, 0] - p[rs, 0] + p[lh, 0] - p[rh, 0]
    ly = p[ls, 1] - p[rs, 1] + p[lh, 1] - p[rh, 1]
    lz = p[ls, 2] - p[rs, 2] + p[lh, 2] - p[rh, 2]
    ux = p[ls, 0] + p[rs, 0] - p[lh, 0] - p[rh, 0]
    uy = p[ls, 1] + p[rs, 1] - p[lh, 1] - p[rh, 1]
    uz = p[ls, 2] + p[rs, 2] - p[lh, 2] - p[rh, 2]
    dot = (ly * uz - lz * uy) * left[0] + (lz * ux - lx * uz) * left[1]
    dot += (lx * uy - ly * ux) * left[2]
    if dot < 0.0:
        state.mirrored[0] += 1
    else:
        state.mirrored[0] = 0
    if state.mirrored[0] < cfg.facing_recovery_frames:
        return False
    state.mirrored[0] = 0
    for j in range(rig.mirror.shape[0]):
        m = rig.mirror[j]
        if m <= j:
            continue
        for a in range(3):
            state.position[j, a], state.position[m, a] = state.position[m, a], state.position[j, a]
            state.velocity[j, a], state.velocity[m, a] = state.velocity[m, a], state.velocity[j, a]
        state.pp[j], state.pp[m] = state.pp[m], state.pp[j]
        state.pv[j], state.pv[m] = state.pv[m], state.pv[j]
        state.vv[j], state.vv[m] = state.vv[m], state.vv[j]
    return True


@equation
def behind_observed_facing(facing: np.ndarray, sensor: np.ndarray) -> bool:
    """The sensor lies behind the observed facing (`observed_facing`): the direction from
    the observed torso centre to it has a negative component along the forward direction."""
    if facing[0] == 0.0:
        return False
    dot = 0.0
    for a in range(3):
        dot += (sensor[a] - facing[4 + a]) * facing[1 + a]
    return bool(dot < 0.0)


# ---------------------------------------------------------------------------------------------
# The proposed method, frame by frame.


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def fusion_block(
    frames: FrameBlock,
    cfg: KernelParams,
    rig: Rig,
    state: FilterState,
    out: BlockResult,
    first: int,
) -> None:
    """The proposed method (``default``, ``paper`` and every mix of switches) over the frames of
    ``frames``, carrying ``state`` from frame to frame and writing every intermediate of frame
    k into ``out[...][first + k]``; ``cfg`` is the method's `fusion.block.KernelParams`. Every
    block kernel below has this signature."""
    n_sensors, n_joints = frames.valid.shape[1], frames.valid.shape[2]
    scratch = frame_scratch(n_sensors, n_joints)
    for k in range(frames.t_ns.shape[0]):
        fusion_frame(frames, k, first + k, cfg, rig, state, out, scratch)


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def frame_scratch(n_sensors: int, n_joints: int) -> tuple[np.ndarray, ...]:
    """Per-frame working arrays, allocated once per block: the previous posterior (J, 3), the
    observation mask as reported and as relabelled (S, J), fresh (J,), moved votes (S, J), the
    relabelled positions (S, J, 3), tracking states (S, J), the consensus mean (3,), the
    weighted sum of a joint's observations (3,), the observed facing (7,), which joints have
    an estimate to project (J,) and the bone projection's shares and velocity gains (J,),
    (J,)."""
    return (
        np.empty((n_joints, 3)),
        np.empty((n_sensors, n_joints), dtype=np.bool_),
        np.empty((n_sensors, n_joints), dtype=np.bool_),
        np.empty(n_joints, dtype=np.bool_),
        np.empty((n_sensors, n_joints), dtype=np.bool_),
        np.empty((n_sensors, n_joints, 3)),
        np.empty((n_sensors, n_joints), dtype=np.uint8),
        np.empty(3),
        np.empty(3),
        np.zeros(7),
        np.empty(n_joints, dtype=np.bool_),
        np.empty(n_joints),
        np.empty(n_joints),
        np.empty(n_joints, dtype=np.int64),
    )


@equation
def fusion_frame(
    frames: FrameBlock,
    k: int,
    o: int,
    cfg: KernelParams,
    rig: Rig,
    state: FilterState,
    out: BlockResult,
    scratch: tuple[np.ndarray, ...],
) -> None:
    """One frame of the proposed method: predict, swap correction, likelihood noise, vote,
    discontinuity, consensus, inferred gain, fuse, update, then skeleton-aware coasting and
    the bone-length projection (docs/method.md, in that order)."""
    (previous, reported, observed, fresh, moved, z, tracking, consensus, weighted_sum, facing,
     active, share, gain, chain) = scratch  # fmt: skip
    n_sensors, n_joints = observed.shape
    t_ns = frames.t_ns[k]

    # 1. Predict every joint over the measured dt, keeping the previous posterior for the vote.
    dt = measured_dt(state.clock, t_ns, cfg.nominal_dt_s)
    out.t_ns[o], out.dt_s[o] = t_ns, dt
    for j in range(n_joints):
        for a in range(3):
            previous[j, a] = state.position[j, a]
        predict(state, j, dt, cfg)
        fresh[j] = is_fresh(state.last_seen_ns[j], t_ns, cfg.reinit_after_ns)

    # 2. Swap correction: relabel the left/right joints of the sensors that see the back.
    for s in range(n_sensors):
        for j in range(n_joints):
            reported[s, j] = is_observation(frames, k, s, j)
    facing[0] = 0.0
    if cfg.swap_correction and cfg.restart_facing:
        observed_facing(frames, k, reported, rig, facing, cfg)
        exchanged = mirror_recovery(state, facing, fresh, rig, cfg)
    else:
        exchanged = False
    for j in range(n_joints):
        out.mirror_recovered[o, j] = exchanged and rig.mirror[j] != j
    for s in range(n_sensors):
        swapped = cfg.swap_correction and swap_decision(
            frames, k, s, reported, fresh, state, rig, facing, cfg
        )
        out.swapped[o, s] = swapped
        for j in range(n_joints):
            source = rig.mirror[j] if swapped else j
            observed[s, j] = reported[s, source]
            tracking[s, j] = frames.tracking_state[k, s, source]
            for a in range(3):
                z[s, j, a] = frames.positions[k, s, source, a]

    for j in range(n_joints):
        seen = False
        for s in range(n_sensors):
            seen = seen or observed[s, j]
        due = sight(state, j, seen, fresh[j], t_ns)
        out.reinitialised[o, j] = due
        predicted = state.position[j]
        innovation_variance = state.pp[j] + cfg.r0

        # 3. Likelihood noise, and 4. the motion vote of every observation.
        votes = 0
        worst = -math.inf
        for s in range(n_sensors):
            moved[s, j] = False
            if not observed[s, j]:
                out.d2[o, s, j] = out.likelihood[o, s, j] = NAN
                out.likelihood_noise[o, s, j] = out.theta[o, s, j] = NAN
                out.vote[o, s, j] = 0
                continue
            if due:  # no prediction to score against: noise r0, no vote
                out.d2[o, s, j] = out.likelihood[o, s, j] = out.theta[o, s, j] = NAN
                out.likelihood_noise[o, s, j] = cfg.r0
                out.vote[o, s, j] = 0
            else:
                d2 = mahalanobis_d2(z[s, j], predicted, innovation_variance)
                out.d2[o, s, j] = d2
                l = likelihood(d2)  # noqa: E741
                out.likelihood[o, s, j] = l
                out.likelihood_noise[o, s, j] = likelihood_noise(l, cfg)
                theta = vote_threshold(z[s, j], s, rig, cfg)
                vote = motion_vote(squared_distance(z[s, j], previous[j]), theta)
                out.theta[o, s, j] = theta
                out.vote[o, s, j] = vote
                moved[s, j] = vote == 1
                votes += vote
            worst = max(worst, out.likelihood_noise[o, s, j])

        # 5. Fast joint: its moved votes are more than half, i.e. they outnumber the still ones.
        fast = votes > 0
        out.fast[o, j] = fast

        # 6. Consensus of a fast joint: the mean of its agreeing (moved) observations.
        rescore = fast and cfg.consensus_scoring
        if rescore:
            count = 0
            consensus[:] = 0.0
            for s in range(n_sensors):
                if moved[s, j]:
                    count += 1
                    for a in range(3):
                        consensus[a] += z[s, j, a]
            for a in range(3):
                consensus[a] /= count

        # 7. Final noise: discontinuity, consensus, inferred gain; 8. fuse by inverse variance.
        information = 0.0
        weighted_sum[:] = 0.0
        for s in range(n_sensors):
            if not observed[s, j]:
                out.noise[o, s, j] = NAN
                continue
            if moved[s, j] != fast:
                noise = discontinuity_noise(worst, cfg)
            elif rescore and moved[s, j]:
                d2 = mahalanobis_d2(z[s, j], consensus, innovation_variance)
                noise = likelihood_noise(likelihood(d2), cfg)
            else:
                noise = out.likelihood_noise[o, s, j]
            noise = inferred_noise(noise, tracking[s, j], cfg)
            out.noise[o, s, j] = noise
            weight = 1.0 / noise
            information += weight
            for a in range(3):
                weighted_sum[a] += weight * z[s, j, a]

        fused_noise = 1.0 / information if seen else NAN
        out.fused_noise[o, j] = fused_noise
        for a in range(3):
            out.fused_measurement[o, j, a] = weighted_sum[a] * fused_noise

        # 9a. Track recovery: sensors agreeing among themselves, none with the prediction, for
        # recovery_frames frames in a row: restart there.
        recovering = False
        if cfg.track_recovery and seen and not due:
            if sensors_disagree(z, observed, out.d2[o], j, cfg):
                state.disagreed[j] += 1
            else:
                state.disagreed[j] = 0
            recovering = state.disagreed[j] >= cfg.recovery_frames
        if recovering or due:
            state.disagreed[j] = 0
        out.recovered[o, j] = recovering
        out.reinitialised[o, j] = due or recovering

        # 9. Update with the fused measurement; restart a due (or recovering) joint there.
        predicted_pp = state.pp[j]
        correct(state, j, seen, due or recovering, information, weighted_sum, out, o, cfg)

        # 9b. Adaptive process noise from the normalised innovation squared.
        if cfg.adaptive_process_noise and seen and not (due or recovering):
            nominal = 0.0
            for s in range(n_sensors):
                if observed[s, j]:
                    nominal += 1.0 / inferred_noise(cfg.r0, tracking[s, j], cfg)
            adapt_process_noise(state, j, out.innovation[o, j], predicted_pp, nominal, cfg)
        out.process_noise[o, j] = state.q[j] if cfg.adaptive_process_noise else configured_q(cfg)
        out.predicted[o, j] = state.initialised[j] and not seen

    # 10. Skeleton-aware coasting, parents first: learn the bones of the joints fused now,
    # keep the unobserved ones to the body, and drop those past the horizon.
    if cfg.skeleton_coasting:
        learn_bone_lengths(state, rig, z, observed, tracking, out.fused_measurement[o], cfg)
        for i in range(n_joints):
            j = rig.order[i]
            parent = rig.parent[j]
            out.bone_length[o, j] = state.bone_length[j]
            if not out.predicted[o, j]:
                if cfg.bone_constraint and state.initialised[j]:
                    constrain_bone(state, j, parent, cfg.bone_constraint_weight)
                    publish_estimate(state, j, out, o, cfg)
                continue
            coast(state, j, parent, dt, cfg)
            publish_estimate(state, j, out, o, cfg)
            if state.last_seen_ns[j] < t_ns - cfg.coast_horizon_ns:
                out.predicted[o, j] = False
                for a in range(3):
                    out.position[o, j, a] = out.velocity[o, j, a] = NAN
                out.position_variance[o, j] = out.velocity_variance[o, j] = NAN
                out.position_velocity_covariance[o, j] = NAN
        # 11. Bone-length projection of every joint with an estimate: into the filter state
        # (feedback), or into the published estimate only.
        if cfg.bone_projection:
            for j in range(n_joints):
                active[j] = math.isfinite(out.position[o, j, 0])
            if cfg.bone_projection_feedback:
                project_bones(state.position, state.velocity, state.pp, state.pv, active,
                              state.bone_length, share, gain, chain, rig, cfg)  # fmt: skip
                for j in range(n_joints):
                    if active[j]:
                        publish_estimate(state, j, out, o, cfg)
            else:
                project_bones(out.position[o], out.velocity[o], out.position_variance[o],
                              out.position_velocity_covariance[o], active, state.bone_length,
                              share, gain, chain, rig, cfg)  # fmt: skip
    else:
        for j in range(n_joints):
            out.bone_length[o, j] = NAN


@equation
def correct(
    state: FilterState,
    j: int,
    seen: bool,
    due: bool,
    information: float,
    weighted_sum: np.ndarray,
    out: BlockResult,
    o: int,
    cfg: KernelParams,
) -> None:
    """Joint ``j``'s correction with its fused measurement z (``out.fused_measurement[o, j]``,
    NaN when unseen), given as information W and weighted sum b: the innovation z - x-_pos (NaN
    without a measurement or on restart), the Kalman update, or the restart of a ``due`` joint
    at z, and the posterior into frame ``o`` of ``out``."""
    fused = out.fused_measurement[o, j]
    for a in range(3):
        out.innovation[o, j, a] = NAN if due else fused[a] - state.position[j, a]
    if due:
        restart(state, j, fused, cfg)
    elif seen:
        update(state, j, information, weighted_sum, cfg)
    publish_estimate(state, j, out, o, cfg)


# ---------------------------------------------------------------------------------------------
# Baselines (docs/method.md "Baselines").


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def raw_block(
    frames: FrameBlock,
    cfg: KernelParams,
    rig: Rig,
    state: FilterState,
    out: BlockResult,
    first: int,
) -> None:
    """``centre``, ``average`` and ``confidence_average``: each frame's observations combined
    into the estimate without a filter. Joint j's estimate is sum w_i z_i / sum w_i over its
    observations, NaN where no weight: ``centre`` w = 1 for the reference sensor only,
    ``average`` w = 1, ``confidence_average`` w = confidence_weight_tracked or, inferred,
    confidence_weight_inferred. ``cfg.raw_weighting`` picks: 0 centre, 1 average, 2 confidence.
    Only the times, the estimate and the fused measurement (the same) are written: every other
    field of ``out`` is a read-only constant (`fusion.baselines.RAW_ABSENT`)."""
    n_sensors, n_joints = frames.valid.shape[1], frames.valid.shape[2]
    mean = np.empty(3)
    for k in range(frames.t_ns.shape[0]):
        o = first + k
        out.t_ns[o] = frames.t_ns[k]
        out.dt_s[o] = measured_dt(state.clock, frames.t_ns[k], cfg.nominal_dt_s)
        for j in range(n_joints):
            total = 0.0
            mean[:] = 0.0
            for s in range(n_sensors):
                if not is_observation(frames, k, s, j):
                    continue
                if cfg.raw_weighting == 0:
                    weight = 1.0 if s == cfg.reference else 0.0
                elif cfg.raw_weighting == 1:
                    weight = 1.0
                elif frames.tracking_state[k, s, j] == INFERRED:
                    weight = cfg.confidence_weight_inferred
                else:
                    weight = cfg.confidence_weight_tracked
                total += weight
                for a in range(3):
                    mean[a] += weight * frames.positions[k, s, j, a]
            for a in range(3):
                value = mean[a] / total if total > 0.0 else NAN
                out.position[o, j, a] = out.fused_measurement[o, j, a] = value


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def centre_kf_block(
    frames: FrameBlock,
    cfg: KernelParams,
    rig: Rig,
    state: FilterState,
    out: BlockResult,
    first: int,
) -> None:
    """``centre_kf``: the reference sensor alone through the fusion step's Kalman filter, with
    the fixed noise r0 for every observation (no likelihood, no votes, no inferred gain). The
    scores it does not compute are read-only constants of ``out``
    (`fusion.baselines.CENTRE_KF_ABSENT`)."""
    n_sensors, n_joints = frames.valid.shape[1], frames.valid.shape[2]
    ref = cfg.reference
    weighted_sum = np.zeros(3)
    for k in range(frames.t_ns.shape[0]):
        o = first + k
        t_ns = frames.t_ns[k]
        dt = measured_dt(state.clock, t_ns, cfg.nominal_dt_s)
        out.t_ns[o], out.dt_s[o] = t_ns, dt
        for j in range(n_joints):
            for s in range(n_sensors):
                out.noise[o, s, j] = NAN  # the reference's is set below
            predict(state, j, dt, cfg)
            fresh = is_fresh(state.last_seen_ns[j], t_ns, cfg.reinit_after_ns)
            seen = is_observation(frames, k, ref, j)
            due = sight(state, j, seen, fresh, t_ns)
            out.reinitialised[o, j] = due
            # the fused measurement is the observation itself, R = r0: W = 1 / r0, b = z / r0
            information = 1.0 / cfg.r0 if seen else 0.0
            out.noise[o, ref, j] = out.fused_noise[o, j] = cfg.r0 if seen else NAN
            for a in range(3):
                z = frames.positions[k, ref, j, a] if seen else NAN
                out.fused_measurement[o, j, a] = z
                weighted_sum[a] = z * information if seen else 0.0
            correct(state, j, seen, due, information, weighted_sum, out, o, cfg)
            out.process_noise[o, j] = configured_q(cfg)
            out.predicted[o, j] = state.initialised[j] and not seen


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def gated_block(
    frames: FrameBlock,
    cfg: KernelParams,
    rig: Rig,
    state: FilterState,
    out: BlockResult,
    first: int,
) -> None:
    """``gated`` (Masse et al.): accept an observation when d2 = ||z - x-_pos||^2 /
    (P-_pos + r0) <= gate (the 3-dof chi-square quantile of gate_probability), fuse the accepted
    ones with the fixed noise r0. A joint observed in ``gated_reinit_frames`` consecutive frames
    with nothing accepted, or due for (re)initialisation, restarts from all its observations."""
    n_sensors, n_joints = frames.valid.shape[1], frames.valid.shape[2]
    observed = np.empty(n_sensors, dtype=np.bool_)
    inside = np.empty(n_sensors, dtype=np.bool_)
    weighted_sum = np.zeros(3)
    for k in range(frames.t_ns.shape[0]):
        o = first + k
        t_ns = frames.t_ns[k]
        dt = measured_dt(state.clock, t_ns, cfg.nominal_dt_s)
        out.t_ns[o], out.dt_s[o] = t_ns, dt
        for j in range(n_joints):
            predict(state, j, dt, cfg)
            fresh = is_fresh(state.last_seen_ns[j], t_ns, cfg.reinit_after_ns)
            seen, any_inside = False, False
            for s in range(n_sensors):
                observed[s] = is_observation(frames, k, s, j)
                seen = seen or observed[s]
            due = sight(state, j, seen, fresh, t_ns)
            # the gate: d2 against the prediction (none for a due joint)
            innovation_variance = state.pp[j] + cfg.r0
            for s in range(n_sensors):
                d2 = NAN
                if observed[s] and not due:
                    d2 = mahalanobis_d2(
                        frames.positions[k, s, j], state.position[j], innovation_variance
                    )
                out.d2[o, s, j] = d2
                inside[s] = d2 <= cfg.gate
                any_inside = any_inside or inside[s]
            # the lost-track count: frames seen with nothing accepted, restart at the limit
            if any_inside or due:
                state.rejected[j] = 0
            elif seen:
                state.rejected[j] += 1
            lost = state.rejected[j] >= cfg.gated_reinit_frames
            if lost:
                state.rejected[j] = 0
            restarting = due or lost
            out.reinitialised[o, j] = restarting
            count = 0
            weighted_sum[:] = 0.0
            for s in range(n_sensors):
                accepted = inside[s] or (observed[s] and restarting)
                out.noise[o, s, j] = cfg.r0 if accepted else (math.inf if observed[s] else NAN)
                if accepted:
                    count += 1
                    for a in range(3):
                        weighted_sum[a] += frames.positions[k, s, j, a]
            # fused with the fixed noise: W = count / r0, b = sum z / r0, z = b / W, R = r0 / count
            information = count / cfg.r0
            for a in range(3):
                weighted_sum[a] /= cfg.r0
                fused = weighted_sum[a] / information if count > 0 else NAN
                out.fused_measurement[o, j, a] = fused
            out.fused_noise[o, j] = cfg.r0 / count if count > 0 else NAN
            correct(state, j, count > 0, restarting, information, weighted_sum, out, o, cfg)
            out.process_noise[o, j] = configured_q(cfg)
            out.predicted[o, j] = state.initialised[j] and count == 0


# ---------------------------------------------------------------------------------------------
# Entry points from Python. The records arrive as plain tuples and are named again here: numba
# types a plain tuple of arrays in C when it dispatches a call, a NamedTuple in Python, which
# costs more than a frame's fusion. Same classes both ways, so the fields keep their names.


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def run_fusion(
    frames: tuple[np.ndarray, ...],
    cfg: tuple[Any, ...],
    rig: tuple[np.ndarray, ...],
    state: tuple[np.ndarray, ...],
    out: tuple[np.ndarray, ...],
    first: int,
) -> None:
    """`fusion_block` of the records given as tuples (`fusion.runner.KernelMethod`)."""
    fusion_block(
        FrameBlock(*frames),
        KernelParams(*cfg),
        Rig(*rig),
        FilterState(*state),
        BlockResult(*out),
        first,
    )


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def run_raw(
    frames: tuple[np.ndarray, ...],
    cfg: tuple[Any, ...],
    rig: tuple[np.ndarray, ...],
    state: tuple[np.ndarray, ...],
    out: tuple[np.ndarray, ...],
    first: int,
) -> None:
    """`raw_block` of the records given as tuples."""
    raw_block(
        FrameBlock(*frames),
        KernelParams(*cfg),
        Rig(*rig),
        FilterState(*state),
        BlockResult(*out),
        first,
    )


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def run_centre_kf(
    frames: tuple[np.ndarray, ...],
    cfg: tuple[Any, ...],
    rig: tuple[np.ndarray, ...],
    state: tuple[np.ndarray, ...],
    out: tuple[np.ndarray, ...],
    first: int,
) -> None:
    """`centre_kf_block` of the records given as tuples."""
    centre_kf_block(
        FrameBlock(*frames),
        KernelParams(*cfg),
        Rig(*rig),
        FilterState(*state),
        BlockResult(*out),
        first,
    )


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def run_gated(
    frames: tuple[np.ndarray, ...],
    cfg: tuple[Any, ...],
    rig: tuple[np.ndarray, ...],
    state: tuple[np.ndarray, ...],
    out: tuple[np.ndarray, ...],
    first: int,
) -> None:
    """`gated_block` of the records given as tuples."""
    gated_block(
        FrameBlock(*frames),
        KernelParams(*cfg),
        Rig(*rig),
        FilterState(*state),
        BlockResult(*out),
        first,
    )


# ---------------------------------------------------------------------------------------------
# Rauch-Tung-Striebel smoothing (docs/method.md "RTS smoothing"), and the bone-length
# projection of the smoothed track.


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def project_track(
    position: np.ndarray,
    velocity: np.ndarray,
    pp: np.ndarray,
    pv: np.ndarray,
    bone_length: np.ndarray,
    rig: tuple[np.ndarray, ...],
    cfg: tuple[Any, ...],
) -> None:
    """`project_bones` on every frame of a track in place: position, velocity (K, J, 3), pp,
    pv (K, J) and the learned bone lengths of each frame (K, J); a joint takes part where its
    position is finite. ``rig`` and ``cfg`` are the `Rig` and `KernelParams` as tuples."""
    named_rig, params = Rig(*rig), KernelParams(*cfg)
    n_joints = pp.shape[1]
    active = np.empty(n_joints, dtype=np.bool_)
    share, gain = np.empty(n_joints), np.empty(n_joints)
    chain = np.empty(n_joints, dtype=np.int64)
    for k in range(pp.shape[0]):
        for j in range(n_joints):
            active[j] = math.isfinite(position[k, j, 0])
        project_bones(position[k], velocity[k], pp[k], pv[k], active, bone_length[k], share,
                      gain, chain, named_rig, params)  # fmt: skip


@njit(cache=True, fastmath=FAST_MATH, nogil=True)
def rts_smooth(history: History, constant_velocity: bool) -> None:
    """Smooth the forward posteriors of ``history`` (a `fusion.block.History`: position,
    velocity (K, J, 3), pp, pv, vv (K, J), dt_s (K,), restarted (K, J)) in place, backwards:
    with P-_{k+1} = F P_k F^T + Q over dt_{k+1} and C = P_k F^T (P-_{k+1})^-1,
    x_k += C (xs_{k+1} - F x_k) and P_k += C (Ps_{k+1} - P-_{k+1}) C^T, for the joints whose
    frame k has an estimate and whose frame k+1 did not restart (a restart breaks the chain)
    and has one. q is ``history.q[k, j]``, the joint's process noise out of frame k."""
    n_frames, n_joints = history.pp.shape
    for k in range(n_frames - 2, -1, -1):
        dt = history.dt_s[k + 1]
        for j in range(n_joints):
            if (
                history.restarted[k + 1, j]
                or not math.isfinite(history.pp[k, j])
                or not math.isfinite(history.pp[k + 1, j])
            ):
                continue
            q = history.q[k, j]
            if not constant_velocity:  # F = 1, Q = q dt: all scalars
                p = history.pp[k, j]
                ahead_variance = p + q * dt
                gain = p / ahead_variance
                for a in range(3):
                    x = history.position[k, j, a]
                    history.position[k, j, a] = x + gain * (history.position[k + 1, j, a] - x)
                spread = history.pp[k + 1, j] - ahead_variance
                history.pp[k, j] = p + gain * spread * gain
                continue
            pp, pv, vv = history.pp[k, j], history.pv[k, j], history.vv[k, j]
            # P- = F P F^T + Q
            m00 = pp + 2.0 * dt * pv + dt * dt * vv + q * dt**3 / 3
            m01 = pv + dt * vv + q * dt * dt / 2
            m11 = vv + q * dt
            # C = P F^T (P-)^-1, with P F^T = [[pp + dt pv, pv], [pv + dt vv, vv]]
            det = m00 * m11 - m01 * m01
            a00, a01, a10, a11 = pp + dt * pv, pv, pv + dt * vv, vv
            c00 = (a00 * m11 - a01 * m01) / det
            c01 = (a01 * m00 - a00 * m01) / det
            c10 = (a10 * m11 - a11 * m01) / det
            c11 = (a11 * m00 - a10 * m01) / det
            for a in range(3):
                x, v = history.position[k, j, a], history.velocity[k, j, a]
                ahead_p = history.position[k + 1, j, a] - (x + dt * v)
                ahead_v = history.velocity[k + 1, j, a] - v
                history.position[k, j, a] = x + c00 * ahead_p + c01 * ahead_v
                history.velocity[k, j, a] = v + c10 * ahead_p + c11 * ahead_v
            # P += C (Ps_{k+1} - P-) C^T
            d00 = history.pp[k + 1, j] - m00
            d01 = history.pv[k + 1, j] - m01
            d11 = history.vv[k + 1, j] - m11
            e00, e01 = c00 * d00 + c01 * d01, c00 * d01 + c01 * d11
            e10, e11 = c10 * d00 + c11 * d01, c10 * d01 + c11 * d11
            history.pp[k, j] = pp + e00 * c00 + e01 * c01
            history.pv[k, j] = pv + e00 * c10 + e01 * c11
            history.vv[k, j] = vv + e10 * c10 + e11 * c11
