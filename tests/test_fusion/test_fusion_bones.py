"""Learned bone lengths and the bone-length projection (docs/method.md "Bone lengths",
"Bone-length projection"), by hand and against independent computations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from fusion_builders import BONES, FRAME_NS, RigScene, make_group

from fusion import FusionConfig, FusionStep, SensorGeometry, TrackingState
from fusion.reference import project_estimates
from fusion.smoother import ForwardHistory, SmoothedFusion

A = np.array([0.0, 1.0, 3.0])
X, Y, Z = np.eye(3)
DEFAULT = FusionConfig.preset("default")


def one_bone(n_sensors: int) -> SensorGeometry:
    """Six joints, one bone (0 -> 1); joints 2-5 only make up the torso the geometry needs."""
    return SensorGeometry(
        np.zeros((0, 2), np.int64), np.array([2, 3, 4, 5]), np.zeros((n_sensors, 3)),
        np.tile(Z, (n_sensors, 1)), np.array([[0, 1]]),
    )  # fmt: skip


def body(child: np.ndarray) -> np.ndarray:
    """(6, 3) positions: the parent at A, the child at ``child``, the torso joints away."""
    return np.stack([A, child, A + Y, A + 2 * Y, A + 3 * Y, A + 4 * Y])


def test_the_bone_length_is_a_clipped_running_mean_corrected_for_its_spread_by_hand():
    """Two sensors give the bone two lengths a frame. By hand, with warm-up 2, clip 4 cm and
    memory 2.5 frames (gain floor 0.4): frame 1 m = mean, v = 0; frame 2 the deviations from
    m, unclipped, m += 1/2 mean(e), v = mean(e^2); frame 3 the deviations clipped at 4 cm,
    m += 0.4 mean(e) (1/3 < 0.4), v += 1/2 (mean(e^2) - v); L = sqrt(m^2 - 2 v). A frame
    in which one sensor infers the child takes only the other's length."""
    config = dataclasses.replace(
        DEFAULT, bone_length_warmup_frames=2, bone_length_clip_m=0.04,
        bone_length_memory_frames=2.5,
    )  # fmt: skip
    step = FusionStep(config, 2, 6, one_bone(2))
    frames = [(0.30, 0.32), (0.33, 0.27), (0.40, 0.30), (0.20, 0.31)]
    results = []
    for k, (a, b) in enumerate(frames):
        positions = np.stack([body(A + a * X), body(A + b * X)])
        states = np.full((2, 6), TrackingState.TRACKED, np.uint8)
        if k == 3:
            states[0, 1] = TrackingState.INFERRED  # sensor 0's 0.20 is not counted
        results.append(step.step(make_group(k * FRAME_NS, positions, states)).bone_length[1])
    m, v = 0.31, 0.0
    assert results[0] == pytest.approx(0.31, abs=1e-12)
    e = np.array([0.33 - m, 0.27 - m])  # 0.02, -0.04
    m, v = m + 0.5 * e.mean(), (e**2).mean()
    assert (m, v) == pytest.approx((0.305, 0.001), abs=1e-12)
    assert results[1] == pytest.approx(math.sqrt(m**2 - 2 * v), abs=1e-12)
    e = np.clip([0.40 - m, 0.30 - m], -0.04, 0.04)  # 0.095 clipped to 0.04, -0.005
    m, v = m + 0.4 * e.mean(), v + 0.5 * ((e**2).mean() - v)
    assert (m, v) == pytest.approx((0.312, 0.00090625), abs=1e-12)
    assert results[2] == pytest.approx(math.sqrt(m**2 - 2 * v), abs=1e-12)
    e = np.clip([0.31 - m], -0.04, 0.04)
    m, v = m + 0.4 * e.mean(), v + 0.4 * ((e**2).mean() - v)
    assert results[3] == pytest.approx(math.sqrt(m**2 - 2 * v), abs=1e-12)


def test_the_learned_length_removes_the_lengthening_by_noise():
    """A 10 cm bone held still, seen by five sensors with 1 cm isotropic noise per axis on each
    joint: the sensors' mean length is about 2 sigma^2 / L = 2 mm too long (computed here from
    the same observations); the learned length, corrected by the spread of the lengths, is
    within 0.5 mm of the true one."""
    rng = np.random.default_rng(3)
    config = dataclasses.replace(DEFAULT, bone_length_memory_frames=1e9)
    step = FusionStep(config, 5, 6, one_bone(5))
    truth = body(A + 0.1 * X)
    lengths = []
    for k in range(600):
        positions = truth + rng.normal(scale=0.01, size=(5, 6, 3))
        lengths += list(np.linalg.norm(positions[:, 1] - positions[:, 0], axis=1))
        result = step.step(make_group(k * FRAME_NS, positions))
    assert np.mean(lengths) - 0.1 > 0.0015
    assert result.bone_length[1] == pytest.approx(0.1, abs=5e-4)


def test_the_projection_splits_the_stretch_by_the_posterior_variances():
    """Two sensors agree on the parent and on the child's distance (0.30 m) but not on its
    direction (1.2 rad apart), so the fused child, their mean, lies short of 0.30 m from the
    parent, and, each view far from the fused one, with the larger variance. Projected, the
    bone is 0.30 m, both joints moved along it, each by its share of the stretch
    (pp_p / (pp_p + pp_c) for the parent), and each velocity by pv / pp times its move (Simon
    & Chia); without the
    projection (the filter itself is the same: the projection only touches the output) the
    estimate is the unprojected one. Six sweeps: each is a Newton step on |d|^2 = L^2, so the
    split is the converged one to 1e-9 (two leave 1e-3 of this 5 cm stretch to the child)."""
    config = dataclasses.replace(DEFAULT, bone_projection=True, bone_projection_sweeps=6)
    projected = FusionStep(config, 2, 6, one_bone(2))
    plain = FusionStep(dataclasses.replace(config, bone_projection=False), 2, 6, one_bone(2))
    direction = np.array([np.cos(1.2), np.sin(1.2), 0.0])
    for k in range(12):
        lift = 0.02 * k * Y  # the body rises, so the velocities are not zero
        positions = np.stack([body(A + 0.3 * X), body(A + 0.3 * direction)]) + lift
        group = make_group(k * FRAME_NS, positions)
        on, off = projected.step(group), plain.step(group)
    bone_length = on.bone_length[1]
    assert bone_length == pytest.approx(0.3, abs=1e-9)  # both sensors' lengths are 0.30
    np.testing.assert_array_equal(on.position_variance, off.position_variance)
    offset = off.position[1] - off.position[0]
    distance = np.linalg.norm(offset)
    assert distance < 0.29
    pp_parent, pp_child = off.position_variance[[0, 1]]
    assert pp_child > 1.2 * pp_parent
    stretch = (bone_length - distance) * offset / distance
    parent_move = -pp_parent / (pp_parent + pp_child) * stretch
    child_move = pp_child / (pp_parent + pp_child) * stretch
    np.testing.assert_allclose(on.position[0] - off.position[0], parent_move, atol=1e-7)
    np.testing.assert_allclose(on.position[1] - off.position[1], child_move, atol=1e-7)
    assert np.linalg.norm(on.position[1] - on.position[0]) == pytest.approx(0.3, rel=1e-12)
    for joint, move in ((0, parent_move), (1, child_move)):
        ratio = off.position_velocity_covariance[joint] / off.position_variance[joint]
        np.testing.assert_allclose(on.velocity[joint] - off.velocity[joint], ratio * move,
                                   atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(on.position[2:], off.position[2:])  # no bone there


def test_the_smoothed_track_is_projected_onto_the_forward_bone_lengths():
    """``smoothed`` with the projection: the RTS-smoothed track, projected frame by frame
    onto the bone lengths the forward filter had learned by then, equals the filterpy
    reference's projection (`project_estimates`, written on P and filterpy's state layout)
    of the plain smoothed track, and puts every bone at its length."""
    scene = RigScene(6, hide_limbs=True)
    n_sensors, n_joints = scene.geometry.sensor_positions.shape[0], 15
    method = SmoothedFusion(FusionStep(DEFAULT, n_sensors, n_joints, scene.geometry), DEFAULT)
    plain = ForwardHistory(DEFAULT)
    lengths = []
    for group in scene.frames(80):
        result = method.step(group)
        plain.record(result)
        lengths.append(result.bone_length.copy())
    smoothed, unprojected = method.finish(), plain.smooth()
    order = sorted((int(c), int(p)) for p, c in BONES)
    order.sort(key=lambda bone: depth(bone[0]))
    moved, sweeps = 0, DEFAULT.bone_projection_sweeps
    for k, bone_lengths in enumerate(lengths):
        states = [
            np.array([[x], [vx], [y], [vy], [z], [vz]])
            for (x, y, z), (vx, vy, vz) in zip(
                unprojected.position[k], unprojected.velocity[k], strict=True
            )
        ]
        moments = (
            unprojected.position_variance[k],
            unprojected.position_velocity_covariance[k],
            unprojected.velocity_variance[k],
        )
        covariances = [
            np.kron(np.eye(3), [[pp, pv], [pv, vv]]) for pp, pv, vv in zip(*moments, strict=True)
        ]
        active = list(np.isfinite(unprojected.position[k, :, 0]))
        known = {j: float(length) for j, length in enumerate(bone_lengths) if np.isfinite(length)}
        project_estimates(states, covariances, order, known, active, sweeps, 2)
        expected = np.array([s[0::2, 0] for s in states])
        np.testing.assert_allclose(smoothed.position[k], expected, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(
            smoothed.velocity[k], np.array([s[1::2, 0] for s in states]), rtol=1e-9, atol=1e-9
        )
        parents, children = BONES.T
        bones = smoothed.position[k, children] - smoothed.position[k, parents]
        distance = np.linalg.norm(bones, axis=1)
        both = np.isfinite(distance) & np.isfinite(bone_lengths[children])
        np.testing.assert_allclose(distance[both], bone_lengths[children][both], rtol=1e-9)
        moved += int((np.abs(smoothed.position[k] - unprojected.position[k]) > 1e-4).any())
    assert moved > 60


def depth(joint: int) -> int:
    """Bones between ``joint`` and the root of `BONES`."""
    parents = {int(c): int(p) for p, c in BONES}
    return 0 if joint not in parents else 1 + depth(parents[joint])
