"""RTS smoothing of a finished session against filterpy's ``KalmanFilter.rts_smoother``, and the
``smoothed`` method's protocol."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from fusion_builders import FRAME_NS, Scene, make_group

from fusion import (
    ForwardHistory,
    FusionConfig,
    FusionError,
    FusionStep,
    SmoothingMethod,
    make_method,
)
from fusion.reference import FilterpyReference

PRESETS = {
    "constant_velocity": FusionConfig.preset("default"),
    "position": FusionConfig.preset("paper"),
}


def transition(config: FusionConfig, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """The reference's per-joint F and Q over ``dt`` with process noise ``q``: state
    [x, vx, y, vy, z, vz] or [x, y, z]."""
    if config.motion_model == "constant_velocity":
        F = np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))
        return F, Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q, block_size=3)
    return np.eye(3), np.eye(3) * q * dt


def filterpy_smoothed(config: FusionConfig, groups: list) -> tuple[np.ndarray, ...]:
    """Smoothed (K, J, 3) positions and velocities (NaN with the position model) and (K, J)
    position variances by filterpy: the reference filter
    forward, recording each joint's x and P, then ``rts_smoother`` per joint and segment (a
    segment starts where the joint was (re)initialised, and is a run of frames with an
    estimate: coasting past its horizon leaves a joint without), with Fs[k], Qs[k] the
    transition into frame k, as ``batch_filter`` uses them, Qs[k] with the joint's process
    noise out of frame k - 1 (adaptive process noise)."""
    n_sensors, n_joints = groups[0].valid.shape
    reference = FilterpyReference(config, n_sensors, n_joints)
    xs, ps, dts, starts, qs, known = [], [], [], [], [], []
    for group in groups:
        result = reference.step(group)
        xs.append([kf.x.copy() for kf in reference.filters])
        ps.append([kf.P.copy() for kf in reference.filters])
        dts.append(result.dt_s)
        starts.append(result.reinitialised.copy())
        qs.append(result.process_noise.copy())
        known.append(np.isfinite(result.position[:, 0]))
    position = np.full((len(groups), n_joints, 3), np.nan)
    velocity = position.copy()
    variance = np.full((len(groups), n_joints), np.nan)
    stride = 2 if config.motion_model == "constant_velocity" else 1
    for joint in range(n_joints):
        begins = [
            k for k in range(len(groups))
            if known[k][joint] and (starts[k][joint] or k == 0 or not known[k - 1][joint])
        ]  # fmt: skip
        for begin in begins:
            end = begin + 1
            while end < len(groups) and known[end][joint] and not starts[end][joint]:
                end += 1
            Xs = np.array([xs[k][joint] for k in range(begin, end)])
            Ps = np.array([ps[k][joint] for k in range(begin, end)])
            Fs, Qs = zip(
                *(transition(config, dts[k], qs[max(k - 1, 0)][joint]) for k in range(begin, end)),
                strict=True,
            )
            x, P, _, _ = reference.filters[joint].rts_smoother(Xs, Ps, list(Fs), list(Qs))
            position[begin:end, joint] = x[:, ::stride, 0]
            if stride == 2:
                velocity[begin:end, joint] = x[:, 1::2, 0]
            variance[begin:end, joint] = P[:, 0, 0]
    return position, velocity, variance


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("model", sorted(PRESETS))
def test_smoothing_matches_filterpy_rts_smoother(model, seed):
    config = PRESETS[model]
    groups = list(Scene(seed, 4, 5).frames(80))  # jittered and skipped frames: dt varies
    assert len({round(g.t_ns - f.t_ns, -5) for f, g in itertools.pairwise(groups)}) > 3
    step, history = FusionStep(config, 4, 5), ForwardHistory(config)
    restarts = 0
    for group in groups:
        result = step.step(group)
        history.record(result)
        restarts += int(result.reinitialised.sum())
    assert restarts > 5  # the first sightings, and joint 0 after its 0.7 s gap: segments
    track = history.smooth()
    position, velocity, variance = filterpy_smoothed(config, groups)
    np.testing.assert_allclose(track.position, position, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(track.velocity, velocity, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(track.position_variance, variance, rtol=1e-9, atol=1e-12)


def test_the_smoothed_method_streams_forward_then_finishes_smoothed():
    groups = list(Scene(3, 4, 5).frames(60))
    method = make_method("smoothed", FusionConfig(), 4, 5)
    forward = FusionStep(FusionConfig(), 4, 5)
    assert isinstance(method, SmoothingMethod)
    assert not isinstance(forward, SmoothingMethod)
    results = []
    for group in groups:
        results.append(method.step(group))
        np.testing.assert_array_equal(results[-1].position, forward.step(group).position)
    track = method.finish()
    assert track.position.shape == (60, 5, 3) and track.velocity.shape == (60, 5, 3)
    np.testing.assert_array_equal(track.t_ns, [g.t_ns for g in groups])
    # the last frame has no future: smoothed equals filtered there
    np.testing.assert_array_equal(track.position[-1], results[-1].position)
    replaced = track.replace_estimate(10, results[10])
    np.testing.assert_array_equal(replaced.position, track.position[10])
    np.testing.assert_array_equal(replaced.noise, results[10].noise)
    with pytest.raises(FusionError, match="not frame 11"):
        track.replace_estimate(11, results[10])


def test_smoothing_reduces_the_error_of_a_noisy_track():
    scene = Scene(4, 5, 6)
    method = make_method("smoothed", FusionConfig(), 5, 6)
    truths, forward = [], []
    for group in scene.frames(150):
        forward.append(method.step(group).position)
        truths.append(scene.truth.copy())
    track = method.finish()
    settled = slice(40, 150)
    forward_error = np.linalg.norm(np.array(forward) - truths, axis=2)[settled]
    smoothed_error = np.linalg.norm(track.position - truths, axis=2)[settled]
    assert np.nanmedian(smoothed_error) < 0.9 * np.nanmedian(forward_error)


def test_a_restart_breaks_the_chain():
    # a joint seen at rest, hidden 0.6 s, then seen 1 m away: the frames before the gap must not
    # be pulled toward the new place, which is another segment
    config = FusionConfig()
    history = ForwardHistory(config)
    step = FusionStep(config, 1, 1)
    a, b = np.array([[[0.0, 1.0, 3.0]]]), np.array([[[1.0, 1.0, 3.0]]])
    times = [k * FRAME_NS for k in range(5)] + [int(0.75e9) + k * FRAME_NS for k in range(5)]
    for k, t_ns in enumerate(times):
        history.record(step.step(make_group(t_ns, a if k < 5 else b)))
    track = history.smooth()
    np.testing.assert_allclose(track.position[:5, 0], np.repeat(a[0], 5, axis=0), atol=1e-12)
    np.testing.assert_allclose(
        track.position[5:, 0], np.repeat(a[0] + [1.0, 0.0, 0.0], 5, axis=0), atol=1e-12
    )


def test_nothing_recorded_cannot_be_smoothed():
    with pytest.raises(FusionError, match="nothing recorded"):
        ForwardHistory(FusionConfig()).smooth()
