"""Swap correction and the adaptive vote threshold (docs/method.md "Left/right swaps and the vote
threshold"), on scenes whose expected values are worked out by hand here."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from fusion_builders import (
    BODY,
    FRAME_NS,
    LEFT_RIGHT,
    MIRROR,
    TORSO,
    arc_rig,
    behind,
    kinect_views,
    make_group,
    pose,
)

from fusion import FusionConfig, FusionError, FusionStep, SensorGeometry, TrackingState, make_method

DEFAULT = FusionConfig.preset("default")
LEFT_WRIST, LEFT_ELBOW, LEFT_KNEE = 7, 5, 11
# the body faces the point of the arc at -67.5 deg, between sensors 0 (-90) and 1 (-45): in
# pose()'s terms forward = (sin yaw, 0, cos yaw) = (sin -67.5, 0, -cos -67.5)
YAW = math.atan2(math.sin(math.radians(-67.5)), -math.cos(math.radians(-67.5)))


def turned_away_scene(n_frames: int, seed: int = 0) -> list:
    """Five sensors on an arc, the body still, facing sensors 0 and 1: sensors 3 and 4 (at 45
    and 90 deg, 112.5 and 157.5 deg off its facing) see its back and report it mirrored. Its
    left wrist, elbow and knee are hidden from sensors 1 and 2 by its turned torso, so among the
    views of them the mirrored ones outnumber the true one (sensor 0): the case where the
    paper's vote follows the mirrored group. 1 cm noise."""
    geometry = arc_rig(5)
    truth = pose(YAW)
    mirrored = behind(YAW, geometry)
    assert mirrored.tolist() == [False, False, False, True, True]
    rng = np.random.default_rng(seed)
    states = np.full((5, len(truth)), TrackingState.TRACKED, dtype=np.uint8)
    states[1:3, [LEFT_WRIST, LEFT_ELBOW, LEFT_KNEE]] = TrackingState.NOT_TRACKED
    groups = []
    for frame in range(n_frames):
        positions = kinect_views(truth, mirrored) + rng.normal(scale=0.01, size=(5, len(truth), 3))
        groups.append(make_group(frame * FRAME_NS, positions, states))
    return groups


def fused_left_limbs(method_name: str, n_frames: int = 30) -> tuple[np.ndarray, np.ndarray, list]:
    """Per frame, the distance of the fused left wrist, elbow, knee from their true positions
    and from the mirrored ones (the right limbs'), and the swapped flags."""
    truth = pose(YAW)
    limbs = [LEFT_WRIST, LEFT_ELBOW, LEFT_KNEE]
    method = make_method(method_name, DEFAULT, 5, len(truth), geometry=arc_rig(5))
    own, mirrored, flags = [], [], []
    for group in turned_away_scene(n_frames):
        result = method.step(group)
        own.append(np.linalg.norm(result.position[limbs] - truth[limbs], axis=1))
        mirrored.append(np.linalg.norm(result.position[limbs] - truth[MIRROR[limbs]], axis=1))
        flags.append(result.swapped.tolist())
    return np.array(own), np.array(mirrored), flags


def test_swap_correction_keeps_the_left_limbs_on_the_left():
    own, mirrored, flags = fused_left_limbs("default")
    # first frame: no prediction, so the facing observed decides (restart facing): the three
    # front views' torso normals outvote the two back views'
    assert all(f == [False, False, False, True, True] for f in flags)
    # the first frame starts every joint at the mean of its views (two of three mirrored for the
    # hidden limbs): the second is on the right side, and once the constant-velocity filter has
    # shed the velocity that jump gave it (a quarter of a second), within a few cm
    assert (own[1:] < mirrored[1:]).all()
    assert own[8:].max() < 0.03
    assert (mirrored[8:] > 0.2).all()


@pytest.mark.parametrize("name", ["default_noswap", "paper"])
def test_without_swap_correction_the_left_limbs_flip_to_the_right(name):
    own, mirrored, flags = fused_left_limbs(name)
    assert not any(any(f) for f in flags)
    # the mirrored views win: the fused left limbs end nearer the right limbs than their own
    assert (own[-10:] > mirrored[-10:]).all()
    assert (own[-10:] > 0.1).all()


def one_joint_geometry(sensor_positions: list, axes: list) -> SensorGeometry:
    """A geometry without left/right pairs for a 4-joint body (the torso must be 4 distinct
    joints), for tests of the vote threshold alone."""
    return SensorGeometry(np.zeros((0, 2), dtype=int), [0, 1, 2, 3], sensor_positions, axes)


def test_adaptive_theta_raises_the_threshold_of_a_far_observation():
    # sensor 0 at the origin looking along +z sees the joint at 4.5 m, sensor 1 at 2 m; one
    # frame later both report it 8 cm further along x
    geometry = one_joint_geometry([[0.0, 0.0, 0.0], [0.0, 0.0, 2.5]], [[0, 0, 2.0], [0, 0, 1]])
    start = np.array([[0.0, 0.0, 4.5]] * 4)
    moved = start + np.array([0.08, 0.0, 0.0])
    step = FusionStep(DEFAULT, 2, 4, geometry)
    step.step(make_group(0, np.stack([start, start])))
    result = step.step(make_group(FRAME_NS, np.stack([moved, moved])))

    k, a, b = DEFAULT.adaptive_theta_k, DEFAULT.depth_noise_a, DEFAULT.depth_noise_b
    sigma_far = a + b * 4.5**2  # 0.01 + 0.001 * 20.25 = 0.03025 m
    assert sigma_far > DEFAULT.theta_f / k  # 0.03025 > 0.02
    assert k * sigma_far == pytest.approx(0.09075, rel=1e-12)
    assert k * (a + b * 2.0**2) < DEFAULT.theta_f  # 3 * 0.014 = 0.042 < 0.06
    np.testing.assert_allclose(result.theta[:, 0], [0.09075, 0.06], rtol=1e-12)
    # 8 cm: still for the far sensor (below 9.075 cm), moved for the near one (above 6 cm)
    np.testing.assert_array_equal(result.vote[:, 0], [-1, 1])


def test_without_adaptive_theta_every_threshold_is_theta_f():
    geometry = one_joint_geometry([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    config = dataclasses.replace(DEFAULT, adaptive_theta=False)
    step = FusionStep(config, 1, 4, geometry)
    start = np.array([[[0.0, 0.0, 4.5]] * 4])
    step.step(make_group(0, start))
    result = step.step(make_group(FRAME_NS, start + np.array([0.08, 0.0, 0.0])))
    np.testing.assert_array_equal(result.theta, np.full((1, 4), 0.06))
    np.testing.assert_array_equal(result.vote, np.ones((1, 4), dtype=np.int8))


def test_a_sensor_behind_a_correctly_predicted_body_is_relabelled():
    geometry = arc_rig(5)
    truth = pose(YAW)
    mirrored = behind(YAW, geometry)
    step = FusionStep(DEFAULT, 5, len(truth), geometry)
    start = np.repeat(truth[None], 5, axis=0)
    start[mirrored] = np.nan  # a good start: only the front views, which label it right
    step.step(make_group(0, start))
    result = step.step(make_group(FRAME_NS, kinect_views(truth, mirrored)))
    np.testing.assert_array_equal(result.swapped, mirrored)
    # relabelled, every view agrees: nothing moved, nothing discontinuous, the body unchanged
    np.testing.assert_array_equal(result.vote, -np.ones_like(result.vote))
    np.testing.assert_allclose(result.position, truth, atol=1e-12)


def test_with_nothing_to_score_the_facing_decides():
    # each sensor sees only the spine (unpaired): both labellings score 0, a tie, so a sensor is
    # relabelled exactly when the predicted torso faces away from it
    geometry = arc_rig(5)
    truth = pose(YAW)
    step = FusionStep(DEFAULT, 5, len(truth), geometry)
    step.step(make_group(0, np.repeat(truth[None], 5, axis=0)))
    spine_only = np.full((5, len(truth), 3), np.nan)
    spine_only[:, 0] = truth[0]
    result = step.step(make_group(FRAME_NS, spine_only))
    np.testing.assert_array_equal(result.swapped, [False, False, False, True, True])


def test_the_switches_are_inactive_without_geometry():
    truth = pose(YAW)
    step = FusionStep(DEFAULT, 5, len(truth))
    for group in turned_away_scene(3):
        result = step.step(group)
    assert not result.swapped.any()
    assert (result.theta[result.vote != 0] == DEFAULT.theta_f).all()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"torso": [3, 4, 9]}, "torso must be 4 distinct"),
        ({"torso": [3, 3, 9, 10]}, "torso must be 4 distinct"),
        ({"left_right": [[3, 4], [4, 5]]}, "must not share a joint"),
        ({"sensor_axes": np.zeros((5, 3))}, "axes non-zero"),
        ({"sensor_positions": np.zeros((4, 3))}, r"must both be \(S, 3\)"),
    ],
)
def test_inconsistent_geometry_is_refused(change, message):
    fields = {
        "left_right": LEFT_RIGHT,
        "torso": TORSO,
        "sensor_positions": arc_rig(5).sensor_positions,
        "sensor_axes": arc_rig(5).sensor_axes,
    }
    with pytest.raises(FusionError, match=message):
        SensorGeometry(**(fields | change))


@pytest.mark.parametrize(
    ("n_sensors", "n_joints", "message"), [(4, 15, "5 sensors"), (5, 10, "0..9")]
)
def test_geometry_that_does_not_fit_the_method_is_refused(n_sensors, n_joints, message):
    with pytest.raises(FusionError, match=message):
        FusionStep(DEFAULT, n_sensors, n_joints, arc_rig(5))


def test_geometry_axes_are_normalised_and_read_only():
    geometry = one_joint_geometry([[0.0, 0.0, 0.0]], [[0.0, 0.0, 2.0]])
    np.testing.assert_array_equal(geometry.sensor_axes, [[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="read-only"):
        geometry.sensor_positions[0, 0] = 1.0


def test_swap_flags_follow_a_body_turning_full_circle():
    # facing the centre sensor at first, then turning at 90 deg/s: every sensor in turn sees the
    # back, up to three at once, and reports it mirrored
    geometry = arc_rig(5)
    step = FusionStep(DEFAULT, 5, 15, geometry)
    rng = np.random.default_rng(1)
    errors, behind_any = [], 0
    for frame in range(121):
        yaw = math.pi + math.radians(90.0) * frame * FRAME_NS * 1e-9
        truth, mirrored = pose(yaw), behind(yaw, geometry)
        noisy = kinect_views(truth, mirrored) + rng.normal(scale=0.01, size=(5, 15, 3))
        result = step.step(make_group(frame * FRAME_NS, noisy))
        if frame:
            np.testing.assert_array_equal(result.swapped, mirrored, err_msg=f"frame {frame}")
        behind_any += int(mirrored.sum() >= 3)
        errors.append(np.linalg.norm(result.position[LEFT_WRIST] - truth[LEFT_WRIST]))
    assert behind_any > 10
    # frame 0 starts from every view, one of them mirrored (the sensor at 90 deg, side-on)
    assert max(errors[1:]) < 0.05


# Facing at a restart: `BODY` with feet (15 left foot, 16 right foot, 12 cm ahead of the ankles).
FOOTED = np.vstack([BODY, [[0.11, -0.9, 0.12], [-0.11, -0.9, 0.12]]])
FOOTED_MIRROR = np.array([*MIRROR, 16, 15])
FEET = np.array([[13, 15], [14, 16]])


def footed_rig(feet: bool) -> SensorGeometry:
    """`arc_rig` for `FOOTED`, its feet paired too, with or without the (ankle, foot) cue."""
    rig = arc_rig()
    pairs = np.vstack([LEFT_RIGHT, [[15, 16]]])
    extra = {"feet": FEET} if feet else {}
    return SensorGeometry(pairs, rig.torso, rig.sensor_positions, rig.sensor_axes, **extra)


def first_frame(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """What the sensors report of `FOOTED` facing ``yaw`` (the ones behind it mirrored), and
    which are behind."""
    truth = pose(yaw, FOOTED)
    back = behind(yaw, arc_rig())
    return np.where(back[:, None, None], truth[FOOTED_MIRROR], truth), back


@pytest.mark.parametrize("yaw_deg", [30.0, 50.0, 290.0, 330.0])
def test_a_body_first_seen_from_behind_by_most_sensors_starts_the_right_way_round(yaw_deg):
    """Three or four of five sensors see the back at the first frame. The feet (foot minus
    ankle, which no mislabelling flips) show the facing: exactly the sensors behind are
    relabelled, and the fused left joints are the true left ones. Without restart facing
    nothing is relabelled; from the torso normals alone the majority (the back views) wins."""
    yaw = math.radians(yaw_deg)
    views, back = first_frame(yaw)
    assert back.sum() >= 3
    truth = pose(yaw, FOOTED)
    config = FusionConfig.preset("default")
    step = FusionStep(config, 5, len(FOOTED), footed_rig(feet=True))
    result = step.step(make_group(0, views))
    np.testing.assert_array_equal(result.swapped, back)
    np.testing.assert_allclose(result.position, truth, atol=1e-9)
    off = dataclasses.replace(config, restart_facing=False)
    unswapped = FusionStep(off, 5, len(FOOTED), footed_rig(feet=True))
    assert not unswapped.step(make_group(0, views)).swapped.any()
    torso_only = FusionStep(config, 5, len(FOOTED), footed_rig(feet=False))
    np.testing.assert_array_equal(torso_only.step(make_group(0, views)).swapped, ~back)


def test_torso_normals_decide_when_the_front_views_are_the_majority():
    """Two of five sensors behind and no feet cue: the majority of the sensors' own torso
    normals is the front's, and the two are relabelled."""
    views, back = first_frame(math.radians(100.0))
    assert 0 < back.sum() <= 2
    step = FusionStep(FusionConfig.preset("default"), 5, len(FOOTED), footed_rig(feet=False))
    np.testing.assert_array_equal(step.step(make_group(0, views)).swapped, back)


@pytest.mark.parametrize("seed", [1, 2])
def test_restart_facing_matches_the_reference(seed):
    """A turning, footed body that vanishes from every sensor for 0.6 s now and then (so it
    restarts, facing anywhere), with noise: the kernel and the filterpy reference relabel the
    same sensors at every frame, and agree on every value."""
    from fusion.reference import FilterpyReference

    rng = np.random.default_rng(seed)
    rig = footed_rig(feet=True)
    config = FusionConfig.preset("default")
    engine = FusionStep(config, 5, len(FOOTED), rig)
    reference = FilterpyReference(config, 5, len(FOOTED), rig)
    yaw, restarts = rng.uniform(0, 2 * np.pi), 0
    for frame in range(120):
        yaw += 0.05
        views, _ = first_frame(yaw)
        views = views + rng.normal(scale=0.01, size=views.shape)
        if frame % 40 >= 22:  # 18 frames = 0.6 s unseen: the body restarts
            views[:] = np.nan
        group = make_group(frame * FRAME_NS, views)
        expected, result = reference.step(group), engine.step(group)
        np.testing.assert_array_equal(result.swapped, expected.swapped, err_msg=f"frame {frame}")
        np.testing.assert_allclose(result.position, expected.position, rtol=1e-9, atol=1e-9)
        restarts += int(result.reinitialised[rig.torso].all())
    assert restarts >= 3


def test_a_body_restarted_mirrored_is_put_right_once_its_feet_are_seen():
    """Facing recovery, by hand: the body is first seen by the two sensors behind it only,
    without feet and with only their torso normals to go by, so it starts mirrored (both are
    taken as reporting its front). From frame 3 every sensor sees it, feet included: the feet
    show it facing against the predicted torso, and at the fifth such frame (7) every pair's
    state is exchanged; from then on the left joints are on the left. The reference agrees."""
    from fusion.reference import FilterpyReference

    yaw = math.radians(290.0)  # sensors 2, 3, 4 behind
    views, back = first_frame(yaw)
    truth = pose(yaw, FOOTED)
    rig = footed_rig(feet=True)
    config = FusionConfig.preset("default")
    engine = FusionStep(config, 5, len(FOOTED), rig)
    reference = FilterpyReference(config, 5, len(FOOTED), rig)
    only_back = np.where(back[:, None, None] & (np.arange(5) >= 3)[:, None, None], views, np.nan)
    only_back[:, 15:] = np.nan  # no feet yet
    for frame in range(12):
        z = only_back if frame < 3 else views
        group = make_group(frame * FRAME_NS, z)
        expected, result = reference.step(group), engine.step(group)
        np.testing.assert_array_equal(result.mirror_recovered, expected.mirror_recovered)
        np.testing.assert_array_equal(result.swapped, expected.swapped)
        np.testing.assert_allclose(result.position, expected.position, rtol=1e-9, atol=1e-9)
        left = np.linalg.norm(result.position[7] - truth[7])
        if frame == 2:
            assert np.linalg.norm(result.position[7] - truth[8]) < 0.01  # mirrored
        assert result.mirror_recovered.any() == (frame == 7)
        if frame >= 8:
            assert left < 0.05
