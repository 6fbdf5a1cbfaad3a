"""The fusion step on small cases whose expected values are worked out by hand here."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from fusion_builders import FRAME_NS, Scene, make_group

from fusion import (
    BlockResult,
    FusionConfig,
    FusionError,
    FusionStep,
    SensorGeometry,
    StepResult,
    TrackingState,
)

DT = FRAME_NS * 1e-9
A = np.array([0.0, 1.0, 3.0])
X, Y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
DEFAULT = FusionConfig.preset("default")
PAPER = FusionConfig.preset("paper")


def cv_prior(config: FusionConfig, dt: float = DT) -> float:
    """Predicted position variance one step after a (re)initialisation, constant velocity:
    pp + 2 dt pv + dt^2 vv + q dt^3 / 3 with pv = 0; q is ``adaptive_q_start`` with adaptive
    process noise (a joint's first prediction), else ``q_accel``."""
    p0, v0 = config.initial_position_variance, config.initial_velocity_variance
    q = config.adaptive_q_start if config.adaptive_process_noise else config.q_accel
    return p0 + dt * dt * v0 + q * dt**3 / 3


def started(config: FusionConfig, n_sensors: int, at: np.ndarray = A) -> FusionStep:
    """A one-joint fusion step initialised with every sensor seeing the joint at ``at``."""
    step = FusionStep(config, n_sensors, 1)
    first = np.repeat(at[None, None, :], n_sensors, axis=0)
    assert step.step(make_group(0, first)).reinitialised[0]
    return step


def test_two_sensors_with_equal_noise_fuse_to_their_mean():
    step = started(PAPER, 2)
    z = np.array([[A + 0.02 * X], [A + 0.02 * Y]])
    result = step.step(make_group(FRAME_NS, z))

    prior = PAPER.initial_position_variance + PAPER.q_position * DT
    d2 = 0.02**2 / (prior + PAPER.r0)
    noise = PAPER.r0 / math.exp(-d2 / 2)
    mean = A + 0.01 * (X + Y)
    gain = prior / (prior + noise / 2)
    np.testing.assert_allclose(result.d2[:, 0], [d2, d2], rtol=1e-12)
    np.testing.assert_allclose(result.noise[:, 0], [noise, noise], rtol=1e-12)
    np.testing.assert_array_equal(result.vote[:, 0], [-1, -1])
    np.testing.assert_allclose(result.fused_measurement[0], mean, rtol=1e-12)
    assert result.fused_noise[0] == pytest.approx(noise / 2, rel=1e-12)
    np.testing.assert_allclose(result.innovation[0], mean - A, atol=1e-15)
    np.testing.assert_allclose(result.position[0], A + gain * (mean - A), rtol=1e-12)
    assert result.position_variance[0] == pytest.approx(prior * (1 - gain), rel=1e-12)


def test_a_jumping_sensor_gets_far_more_noise_and_barely_moves_the_joint():
    step = started(DEFAULT, 5)
    z = np.repeat(A[None, None, :], 5, axis=0)
    z[4, 0, 0] += 0.5
    result = step.step(make_group(FRAME_NS, z))

    prior, r0, l_min = cv_prior(DEFAULT), DEFAULT.r0, DEFAULT.l_min
    assert math.exp(-0.25 / (prior + r0) / 2) < l_min  # the jump's likelihood is floored
    np.testing.assert_array_equal(result.vote[:, 0], [-1, -1, -1, -1, 1])
    assert not result.fast[0]
    np.testing.assert_allclose(result.noise[:, 0], [r0] * 4 + [r0 / l_min], rtol=1e-12)
    fused_x = 0.5 * l_min / (4 + l_min)
    fused_noise = r0 / (4 + l_min)
    assert result.fused_measurement[0, 0] == pytest.approx(fused_x, rel=1e-9)
    assert result.fused_noise[0] == pytest.approx(fused_noise, rel=1e-12)
    gain = prior / (prior + fused_noise)
    assert result.position[0, 0] == pytest.approx(gain * fused_x, rel=1e-9)
    assert result.noise[4, 0] > 100 * result.noise[:4, 0].max()
    assert np.linalg.norm(result.position[0] - A) < 0.01


def test_fast_joint_consensus_and_discontinuity_by_hand():
    config = dataclasses.replace(DEFAULT, discontinuity_gain=2.0)
    step = started(config, 4)
    b = A + 0.1 * X
    z = np.array([[b], [b], [b + 0.01 * Y], [A]])
    result = step.step(make_group(FRAME_NS, z))

    prior, r0 = cv_prior(config), config.r0
    s = prior + r0
    base = [r0 / math.exp(-np.sum((zi[0] - A) ** 2) / s / 2) for zi in z]
    consensus = b + 0.01 / 3 * Y
    rescored = [r0 / math.exp(-np.sum((zi[0] - consensus) ** 2) / s / 2) for zi in z[:3]]
    np.testing.assert_array_equal(result.vote[:, 0], [1, 1, 1, -1])
    assert result.fast[0]
    np.testing.assert_allclose(result.likelihood_noise[:, 0], base, rtol=1e-12)
    np.testing.assert_allclose(result.noise[:3, 0], rescored, rtol=1e-12)
    assert result.noise[3, 0] == pytest.approx(2.0 * max(base), rel=1e-12)
    weights = 1 / np.array([*rescored, 2.0 * max(base)])
    fused = (weights[:, None] * z[:, 0]).sum(axis=0) / weights.sum()
    np.testing.assert_allclose(result.fused_measurement[0], fused, rtol=1e-12)


def test_votes_measure_from_the_previous_estimate_not_the_prediction():
    step = FusionStep(DEFAULT, 2, 1)
    for frame in range(8):  # steady motion at 3 m/s: the prediction runs 10 cm ahead
        z = np.repeat((A + 0.1 * frame * X)[None, None, :], 2, axis=0)
        previous = step.step(make_group(frame * FRAME_NS, z))
    assert np.linalg.norm(DT * previous.velocity[0]) > DEFAULT.theta_f
    at_previous = previous.position[0]
    ahead = at_previous + DT * previous.velocity[0]
    result = step.step(make_group(8 * FRAME_NS, np.array([[at_previous], [ahead]])))
    np.testing.assert_array_equal(result.vote[:, 0], [-1, 1])


def test_half_the_votes_moved_is_not_fast():
    step = started(DEFAULT, 4)
    z = np.array([[A + 0.1 * X], [A + 0.1 * X], [A], [A]])
    result = step.step(make_group(FRAME_NS, z))
    np.testing.assert_array_equal(result.vote[:, 0], [1, 1, -1, -1])
    assert not result.fast[0]
    # in a slow joint the moved observations are the discontinuous ones
    worst = result.likelihood_noise[:, 0].max()
    np.testing.assert_array_equal(result.noise[:2, 0], [worst, worst])


def follow(config: FusionConfig, n_moving: int = 12) -> tuple[list[float], float]:
    """Five sensors see a joint rest for 10 frames, then four see it move at 2 m/s along x
    while the fifth stays stuck where it rested. Returns the fused position's lag behind the
    four (m, per moving frame) and, at the end, the stuck sensor's noise over a mover's."""
    step = FusionStep(config, 5, 1)
    lags, truth = [], A.copy()
    for frame in range(10 + n_moving):
        if frame >= 10:
            truth = truth + 2.0 * DT * X
        z = np.repeat(truth[None, None, :], 5, axis=0)
        z[4, 0] = A
        result = step.step(make_group(frame * FRAME_NS, z))
        if frame >= 10:
            lags.append(float(np.linalg.norm(result.position[0] - truth)))
    return lags, float(result.noise[4, 0] / result.noise[0, 0])


def test_fast_motion_seen_by_four_of_five_is_followed_without_lag():
    lags, stuck_over_mover = follow(DEFAULT)
    # the rule alone: without consensus scoring, and without the rules that would bring the
    # lost joint back (track recovery, tested below) or follow it faster (adaptive q)
    without = dataclasses.replace(
        DEFAULT, consensus_scoring=False, track_recovery=False, adaptive_process_noise=False
    )
    paper_lags, _ = follow(without)
    assert max(lags) < 0.05  # never more than one frame's travel (6.7 cm) behind
    assert lags[-1] < 0.01  # within 1 cm of the four after 12 frames (0.4 s)
    assert stuck_over_mover > 1000
    # without consensus scoring the movers are scored against the lagging prediction: all
    # observations get the same floored noise, the stuck one drags the joint, and it is lost
    assert all(p > c for p, c in zip(paper_lags[1:], lags[1:], strict=True))
    assert paper_lags[-1] > 0.5


@pytest.mark.parametrize(("config", "gain"), [(DEFAULT, 4.0), (PAPER, 1.0)])
def test_inferred_gain_multiplies_the_final_noise(config, gain):
    step = started(config, 4)
    z = np.repeat(A[None, None, :], 4, axis=0)
    z[3, 0, 0] += 0.5  # a discontinuous, inferred jump: its max noise, then the gain
    states = np.array([[2], [1], [2], [1]], dtype=np.uint8)
    result = step.step(make_group(FRAME_NS, z, states))
    r0 = config.r0
    expected = [r0, gain * r0, r0, gain * r0 / config.l_min]
    np.testing.assert_allclose(result.noise[:, 0], expected, rtol=1e-12)
    np.testing.assert_allclose(result.likelihood_noise[:3, 0], [r0] * 3, rtol=1e-12)


def test_entries_that_are_no_observation_never_enter():
    wild = A + 5.0 * (X - Y)
    z = np.array([[A], [wild], [wild], [[np.nan, 0.0, 0.0]]])
    states = np.array([[2], [TrackingState.NOT_TRACKED], [2], [2]], dtype=np.uint8)
    valid = np.array([[True], [True], [False], [True]])
    step = FusionStep(DEFAULT, 4, 1)
    for frame in range(3):
        result = step.step(make_group(frame * FRAME_NS, z, states, valid))
        np.testing.assert_allclose(result.fused_measurement[0], A, rtol=1e-12)
        np.testing.assert_allclose(result.position[0], A, rtol=1e-12)
        assert np.isnan(result.noise[1:, 0]).all() and np.isnan(result.d2[1:, 0]).all()
        np.testing.assert_array_equal(result.vote[1:, 0], [0, 0, 0])


def test_frames_without_observations_only_predict():
    """Without skeleton-aware coasting (and a fixed q), an unobserved joint is the plain
    constant-velocity prediction."""
    config = dataclasses.replace(DEFAULT, skeleton_coasting=False, adaptive_process_noise=False)
    step = FusionStep(config, 2, 1)
    for frame in range(4):
        z = np.repeat((A + 0.05 * frame * X)[None, None, :], 2, axis=0)
        before = step.step(make_group(frame * FRAME_NS, z))
    (pp, pv), (_, vv) = step.covariances()[0]
    dt = 2 * DT
    q = DEFAULT.q_accel
    result = step.step(make_group(5 * FRAME_NS, np.full((2, 1, 3), np.nan)))
    assert result.dt_s == pytest.approx(dt, rel=1e-12)
    assert np.linalg.norm(before.velocity[0]) > 0.5
    np.testing.assert_allclose(result.position[0], before.position[0] + dt * before.velocity[0])
    np.testing.assert_array_equal(result.velocity[0], before.velocity[0])
    expected_pp = pp + 2 * dt * pv + dt * dt * vv + q * dt**3 / 3
    assert result.position_variance[0] == pytest.approx(expected_pp, rel=1e-12)
    assert result.velocity_variance[0] == pytest.approx(vv + q * dt, rel=1e-12)
    assert result.position_variance[0] > before.position_variance[0]
    assert np.isnan(result.fused_measurement).all() and np.isnan(result.innovation).all()
    assert np.isnan(result.fused_noise).all() and np.isnan(result.d2).all()
    assert not result.reinitialised[0] and not result.vote.any()


def test_position_model_predicts_by_a_random_walk_and_has_no_velocity():
    step = started(PAPER, 1)
    result = step.step(make_group(3 * FRAME_NS, np.full((1, 1, 3), np.nan)))
    np.testing.assert_allclose(result.position[0], A, rtol=1e-12)
    expected = PAPER.initial_position_variance + PAPER.q_position * 3 * DT
    assert result.position_variance[0] == pytest.approx(expected, rel=1e-12)
    assert np.isnan(result.velocity).all() and np.isnan(result.velocity_variance).all()


@pytest.mark.parametrize(("gap_s", "reinitialised"), [(0.6, True), (0.4, False)])
def test_joint_unseen_longer_than_reinit_after_s_restarts(gap_s, reinitialised):
    step = started(DEFAULT, 2)
    t_ns = 0
    while t_ns < gap_s * 1e9 - FRAME_NS:
        t_ns += FRAME_NS
        step.step(make_group(t_ns, np.full((2, 1, 3), np.nan)))
    c = A + 0.3 * X
    result = step.step(make_group(int(gap_s * 1e9), np.repeat(c[None, None, :], 2, axis=0)))
    assert result.reinitialised[0] == reinitialised
    if reinitialised:
        np.testing.assert_allclose(result.position[0], c, rtol=1e-12)
        np.testing.assert_array_equal(result.velocity[0], [0.0, 0.0, 0.0])
        assert result.position_variance[0] == DEFAULT.initial_position_variance
        assert result.velocity_variance[0] == DEFAULT.initial_velocity_variance
        assert np.isnan(result.d2).all() and np.isnan(result.innovation).all()
        np.testing.assert_array_equal(result.vote[:, 0], [0, 0])
        np.testing.assert_array_equal(result.noise[:, 0], [DEFAULT.r0, DEFAULT.r0])
    else:
        assert np.isfinite(result.d2).all()
        assert 0 < np.linalg.norm(result.position[0] - A) < 0.3


def test_dt_is_measured_from_timestamps():
    step = FusionStep(DEFAULT, 1, 1)
    z = A[None, None, :]
    times = [5 * FRAME_NS, 6 * FRAME_NS, 8 * FRAME_NS, 8 * FRAME_NS, 7 * FRAME_NS]
    dts = [step.step(make_group(t, z)).dt_s for t in times]
    nominal = DEFAULT.nominal_dt_s
    np.testing.assert_allclose(dts, [nominal, DT, 2 * DT, nominal, nominal], rtol=1e-12)


def test_joint_never_seen_has_no_estimate_until_it_is():
    step = FusionStep(DEFAULT, 1, 2)
    z = np.array([[A, [np.nan] * 3]])
    for frame in range(3):
        result = step.step(make_group(frame * FRAME_NS, z))
        assert np.isfinite(result.position[0]).all()
        assert np.isnan(result.position[1]).all() and np.isnan(result.position_variance[1])
    b = A + 1.0
    result = step.step(make_group(3 * FRAME_NS, np.array([[A, b]])))
    np.testing.assert_array_equal(result.reinitialised, [False, True])
    np.testing.assert_allclose(result.position[1], b, rtol=1e-12)


def test_dropouts_and_a_dead_sensor_keep_the_filter_finite_and_on_track():
    n_sensors, n_joints = 5, 6
    step = FusionStep(DEFAULT, n_sensors, n_joints)
    recording = Scene(11, n_sensors, n_joints)
    errors = []
    for frame, group in enumerate(recording.frames(300)):
        result = step.step(group)
        assert np.isfinite(np.stack((step.state.position, step.state.velocity))).all()
        assert (np.linalg.eigvalsh(step.covariances()) > 0).all()
        if frame > 150:  # the last sensor is dead by now
            assert not group.valid[-1].any()
            assert np.isfinite(result.position).all()
            errors.append(np.linalg.norm(result.position - recording.truth, axis=1))
    assert np.median(errors) < 0.03


def test_results_are_fresh_arrays():
    step = FusionStep(DEFAULT, 2, 3)
    z = np.repeat(np.repeat(A[None, None, :], 2, axis=0), 3, axis=1)
    first = step.step(make_group(0, z))
    second = step.step(make_group(FRAME_NS, z + 0.01))
    for name in ("position", "velocity", "position_variance", "velocity_variance", "noise"):
        assert not np.shares_memory(getattr(first, name), getattr(second, name)), name
    assert not np.shares_memory(second.position, step.state.position)


def test_a_group_of_the_wrong_shape_is_refused():
    step = FusionStep(DEFAULT, 2, 3)
    with pytest.raises(FusionError, match="built for"):
        step.step(make_group(0, np.zeros((3, 3, 3))))


def test_a_block_result_has_every_step_result_field_by_name():
    assert BlockResult._fields == tuple(f.name for f in dataclasses.fields(StepResult))


def test_coasting_decays_the_velocity_and_drops_the_joint_past_the_horizon():
    """Hand-computed coasting: after the plain prediction over dt the velocity, pv and vv are
    multiplied by f = exp(-dt / 0.1), f and f^2; past coast_horizon_s (0.3 s) without an
    observation the estimate is NaN, and it is not predicted."""
    config = dataclasses.replace(DEFAULT, adaptive_process_noise=False)
    step = FusionStep(config, 2, 1)
    for frame in range(4):
        z = np.repeat((A + 0.05 * frame * X)[None, None, :], 2, axis=0)
        before = step.step(make_group(frame * FRAME_NS, z))
    (_, pv), (_, vv) = step.covariances()[0]
    dt, q = 2 * DT, config.q_accel
    result = step.step(make_group(5 * FRAME_NS, np.full((2, 1, 3), np.nan)))
    f = np.exp(-dt / config.coast_velocity_time_s)
    assert result.predicted[0] and not result.reinitialised[0]
    np.testing.assert_allclose(result.position[0], before.position[0] + dt * before.velocity[0])
    np.testing.assert_allclose(result.velocity[0], f * before.velocity[0], rtol=1e-12)
    expected_pv = f * (pv + dt * vv + q * dt * dt / 2)
    assert result.position_velocity_covariance[0] == pytest.approx(expected_pv, rel=1e-12)
    assert result.velocity_variance[0] == pytest.approx(f * f * (vv + q * dt), rel=1e-12)
    # the next prediction starts from the decayed velocity
    later = step.step(make_group(6 * FRAME_NS, np.full((2, 1, 3), np.nan)))
    np.testing.assert_allclose(
        later.position[0], result.position[0] + DT * result.velocity[0], rtol=1e-12
    )
    # last seen at frame 3 (0.1 s): frames 4-12 are within 0.3 s, frame 13 (0.333 s) is not
    for frame in range(7, 13):
        assert step.step(make_group(frame * FRAME_NS, np.full((2, 1, 3), np.nan))).predicted[0]
    gone = step.step(make_group(13 * FRAME_NS, np.full((2, 1, 3), np.nan)))
    assert not gone.predicted[0] and np.isnan(gone.position[0]).all()
    assert np.isnan(gone.position_variance[0])


def test_coasting_keeps_a_joint_at_its_bone_length_from_the_parent():
    """A parent (joint 0) and child (joint 1) 0.3 m apart fused for 10 frames learn the bone
    (0.3 m exactly: every length equals the first); the child then drops out and moves
    away in its prediction, and is put back at 0.3 m from the parent along its direction."""
    geometry = SensorGeometry(
        np.zeros((0, 2), np.int64), np.array([2, 3, 4, 5]), np.zeros((2, 3)),
        np.tile([0.0, 0.0, 1.0], (2, 1)), np.array([[0, 1]]),
    )  # fmt: skip
    config = dataclasses.replace(DEFAULT, adaptive_process_noise=False)
    step = FusionStep(config, 2, 6, geometry)
    body = np.stack([A, A + 0.3 * X, A + Y, A + 2 * Y, A + 3 * Y, A + 4 * Y])
    for frame in range(10):
        moving = body + 0.04 * frame * Y  # the whole body rises at 1.2 m/s
        result = step.step(make_group(frame * FRAME_NS, np.repeat(moving[None], 2, axis=0)))
    assert result.bone_length[1] == pytest.approx(0.3, rel=1e-12)
    assert np.isnan(result.bone_length[0])  # the root has no bone
    z = np.repeat((body + 0.04 * 10 * Y)[None], 2, axis=0)
    z[:, 1] = np.nan
    result = step.step(make_group(10 * FRAME_NS, z))
    assert result.predicted[1]
    offset = result.position[1] - result.position[0]
    assert np.linalg.norm(offset) == pytest.approx(0.3, rel=1e-12)


def test_track_recovery_restarts_a_joint_its_sensors_agree_is_elsewhere():
    """The position model (paper's) with track recovery: three sensors see a joint at A, then
    all at A + 1 m. Every observation is then beyond recovery_d2 of the prediction and the
    three agree, so the count runs 1, 2, 3 over frames 5-7 and the joint restarts at frame 7
    at exactly their mean; before, the floored likelihoods barely move it (paper's lost
    track). Without the switch it is still lost at frame 7."""
    config = dataclasses.replace(PAPER, track_recovery=True)
    for recovery, cfg in ((True, config), (False, PAPER)):
        step = FusionStep(cfg, 3, 1)
        for frame in range(8):
            at = A if frame < 5 else A + X
            result = step.step(make_group(frame * FRAME_NS, np.repeat(at[None, None], 3, axis=0)))
            if frame == 6:
                assert np.linalg.norm(result.position[0] - A) < 0.01
                assert (result.d2[:, 0] > cfg.recovery_d2).all() and not result.recovered[0]
        assert result.recovered[0] == recovery and result.reinitialised[0] == recovery
        if recovery:
            np.testing.assert_allclose(result.position[0], A + X, rtol=1e-15, atol=1e-15)
            assert np.isnan(result.innovation[0]).all()
            assert result.position_variance[0] == cfg.initial_position_variance
        else:
            assert np.linalg.norm(result.position[0] - A) < 0.01


def test_track_recovery_needs_the_sensors_to_agree():
    """Two sensors jump 1 m apart in opposite directions: both disagree with the prediction,
    but not with each other's, so no restart."""
    step = FusionStep(dataclasses.replace(PAPER, track_recovery=True), 2, 1)
    for frame in range(8):
        z = np.array([[A], [A]]) if frame < 5 else np.array([[A + X], [A - X]])
        result = step.step(make_group(frame * FRAME_NS, z))
        assert not result.recovered[0]


def test_adaptive_process_noise_by_hand():
    """One frame of the NIS rule worked out: a joint started at A by two tracked sensors,
    then both see it 5 cm along x. NIS = y^2 / (3 (P- + r0 / 2)), nis = 0.7 + 0.3 NIS,
    q = clip(q0 clip(nis / 0.1, 1/2, 2), 10, 2000) with q0 = adaptive_q_start."""
    step = started(DEFAULT, 2)
    result = step.step(make_group(FRAME_NS, np.repeat((A + 0.05 * X)[None, None], 2, axis=0)))
    prior = cv_prior(DEFAULT)
    y = result.innovation[0]
    np.testing.assert_allclose(y, 0.05 * X, atol=1e-15)  # the first frame: at rest, at A
    nis = 0.05**2 / (3 * (prior + DEFAULT.r0 / 2))
    smoothed = 0.7 * 1.0 + 0.3 * nis
    factor = min(max(smoothed / 0.1, 0.5), 2.0)
    expected = min(max(DEFAULT.adaptive_q_start * factor, 10.0), 2000.0)
    assert result.process_noise[0] == pytest.approx(expected, rel=1e-12)
    # the next prediction uses it: P- = pp + 2 dt pv + dt^2 vv + q dt^3 / 3
    (pp, pv), (_, vv) = step.covariances()[0]
    after = step.step(make_group(2 * FRAME_NS, np.full((2, 1, 3), np.nan)))
    del after  # unobserved: coasting decays v but leaves pp as predicted
    expected_pp = pp + 2 * DT * pv + DT * DT * vv + expected * DT**3 / 3
    assert step.state.pp[0] == pytest.approx(expected_pp, rel=1e-12)
