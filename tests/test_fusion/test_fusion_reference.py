"""The engine against the filterpy reference, frame by frame on random structured scenes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fusion_builders import BONES, LEFT_RIGHT, RigScene, Scene, nudge_off_threshold

from fusion import FusionConfig, FusionStep, StepResult
from fusion.reference import FilterpyReference

DISCRETE = ("vote", "fast", "reinitialised", "swapped")
CONTINUOUS = tuple(  # every other array of the result
    f.name for f in dataclasses.fields(StepResult) if f.name not in (*DISCRETE, "t_ns", "dt_s")
)

CONFIGS = {
    "default": FusionConfig.preset("default"),
    "paper": FusionConfig.preset("paper"),
    # the position model with consensus scoring, and gains other than 1
    "mixed": dataclasses.replace(
        FusionConfig.preset("paper"),
        consensus_scoring=True,
        inferred_gain=3.0,
        discontinuity_gain=2.0,
    ),
    "cv_no_consensus": dataclasses.replace(
        FusionConfig.preset("default"), consensus_scoring=False, q_accel=4.0
    ),
    # the new rules one at a time, with constants that make them act often
    "adaptive_only": dataclasses.replace(
        FusionConfig.preset("default"),
        track_recovery=False,
        skeleton_coasting=False,
        adaptive_q_min=0.2,
        adaptive_q_max_step=3.0,
    ),
    "recovery_only": dataclasses.replace(
        FusionConfig.preset("paper"),
        track_recovery=True,
        recovery_d2=9.0,
        recovery_agreement_m=0.3,
        recovery_frames=2,
    ),
    "coasting_only": dataclasses.replace(
        FusionConfig.preset("default"),
        adaptive_process_noise=False,
        track_recovery=False,
        coast_horizon_s=0.1,
    ),
}


def assert_same(engine: StepResult, reference: StepResult, frame: int) -> None:
    assert engine.t_ns == reference.t_ns
    assert engine.dt_s == pytest.approx(reference.dt_s, rel=1e-12)
    for name in DISCRETE:
        np.testing.assert_array_equal(
            getattr(engine, name), getattr(reference, name), err_msg=f"{name}, frame {frame}"
        )
    for name in CONTINUOUS:
        np.testing.assert_allclose(
            getattr(engine, name),
            getattr(reference, name),
            rtol=1e-9,
            atol=1e-9,
            err_msg=f"{name}, frame {frame}",
        )


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_engine_matches_filterpy_reference(name, seed):
    config = CONFIGS[name]
    n_sensors, n_joints, n_frames = 5, 10, 120
    engine = FusionStep(config, n_sensors, n_joints)
    reference = FilterpyReference(config, n_sensors, n_joints)
    seen = {"fast": 0, "discontinuous": 0, "reinitialised": 0, "inferred": 0}
    new = {"recovered": 0, "predicted": 0, "dropped": 0, "q_moved": 0}
    for frame, group in enumerate(Scene(seed, n_sensors, n_joints).frames(n_frames)):
        nudge_off_threshold(group, engine.state.position, config.theta_f)
        expected = reference.step(group)
        result = engine.step(group)
        assert_same(result, expected, frame)
        seen["fast"] += int(result.fast.sum())
        voted = result.vote != 0
        seen["discontinuous"] += int((voted & ((result.vote == 1) != result.fast)).sum())
        seen["reinitialised"] += int(result.reinitialised.sum())
        seen["inferred"] += int((group.tracking_state == 1).sum())
        new["recovered"] += int(result.recovered.sum())
        new["predicted"] += int(result.predicted.sum())
        unseen = ~np.isfinite(result.fused_measurement[:, 0])
        new["dropped"] += int((unseen & ~np.isfinite(result.position[:, 0])).sum())
        q = result.process_noise[np.isfinite(result.process_noise)]
        new["q_moved"] += int((q != config.q_accel).sum())
    # the scene exercised every rule, not just the quiet path
    if config.adaptive_process_noise and config.motion_model == "constant_velocity":
        assert new["q_moved"] > 100
    if name == "recovery_only":  # default's constants seldom fire on this scene
        assert new["recovered"] > 0
    if config.skeleton_coasting:
        assert new["predicted"] > 0 and new["dropped"] > 0
    assert seen["fast"] > 20
    assert seen["discontinuous"] > 20
    assert seen["reinitialised"] > n_joints
    assert seen["inferred"] > 100


RIG_CONFIGS = {
    "default": FusionConfig.preset("default"),
    "swap_only": dataclasses.replace(FusionConfig.preset("default"), adaptive_theta=False),
    "theta_only": dataclasses.replace(FusionConfig.preset("default"), swap_correction=False),
    # the position model with both switches and a floor that caps more scores
    "paper_switched": dataclasses.replace(
        FusionConfig.preset("paper"), swap_correction=True, adaptive_theta=True, l_min=1e-3
    ),
}


BONE_CONFIGS = {
    "projected": FusionConfig.preset("default"),
    "pulled_and_projected": dataclasses.replace(
        FusionConfig.preset("default"), bone_constraint=True
    ),
    "pulled_only": dataclasses.replace(
        FusionConfig.preset("default"), bone_constraint=True, bone_projection=False
    ),
    "fed_back": dataclasses.replace(FusionConfig.preset("default"), bone_projection_feedback=True),
    "fused_lengths": dataclasses.replace(
        FusionConfig.preset("default"), bone_length_source="fused", bone_projection_sweeps=4
    ),
    "median_lengths": dataclasses.replace(
        FusionConfig.preset("default"), bone_length_source="fused_median", bone_projection_sweeps=0
    ),
    # the position model: no velocity to project; a short warm-up, a tight clip
    "position_model": dataclasses.replace(
        FusionConfig.preset("paper"),
        skeleton_coasting=True,
        bone_projection=True,
        bone_length_warmup_frames=2,
        bone_length_clip_m=0.02,
        bone_length_memory_frames=20.0,
    ),
}


@pytest.mark.parametrize("seed", [4, 5])
@pytest.mark.parametrize("name", sorted(BONE_CONFIGS))
def test_engine_matches_filterpy_reference_coasting_on_the_bones(seed, name):
    """Skeleton-aware coasting with the rig's bones: both wrists drop out of every
    sensor, within and past the horizon; the learned bone lengths (from the sensors' own
    lengths, the fused ones, or their median), the decayed velocities, the positions put at
    bone length, the dropped estimates, the observed joints pulled half-way to their bone
    length (the bone-length constraint) and the skeleton projected onto its bone lengths, into
    the output or fed back, match the reference. Physical checks beside: a predicted joint
    lies at its bone length from its parent, and with the projection so does every joint
    with an estimate."""
    config = BONE_CONFIGS[name]
    scene = RigScene(seed, hide_limbs=True)
    n_sensors, n_joints = scene.geometry.sensor_positions.shape[0], 15
    engine = FusionStep(config, n_sensors, n_joints, scene.geometry)
    reference = FilterpyReference(config, n_sensors, n_joints, scene.geometry)
    placed = dropped = projected = 0
    lengths = set()
    for frame, group in enumerate(scene.frames(90)):
        expected = reference.step(group)
        result = engine.step(group)
        assert_same(result, expected, frame)
        for joint, parent in ((7, 5), (8, 6)):
            if result.predicted[joint]:
                distance = np.linalg.norm(result.position[joint] - result.position[parent])
                assert distance == pytest.approx(result.bone_length[joint], rel=1e-9)
                placed += 1
            elif np.isnan(result.fused_measurement[joint]).all():  # unseen past the horizon
                assert np.isnan(result.position[joint]).all()
                dropped += 1
        lengths.add(float(result.bone_length[11]))
        if config.bone_projection:
            parents, children = BONES.T
            distance = np.linalg.norm(result.position[children] - result.position[parents], axis=1)
            both = np.isfinite(distance) & np.isfinite(result.bone_length[children])
            np.testing.assert_allclose(
                distance[both], result.bone_length[children][both], rtol=1e-9
            )
            projected += int(both.sum())
    assert placed > 10 and dropped > 10, (placed, dropped)
    assert len(lengths) > 20  # the knee's bone length was learned all along
    if config.bone_projection:
        assert projected > 90 * 10


@pytest.mark.parametrize("seed", [4, 5])
@pytest.mark.parametrize("name", sorted(RIG_CONFIGS))
def test_engine_matches_filterpy_reference_with_swaps_and_adaptive_theta(name, seed):
    """A turning body on the paper's rig, its back seen by some sensors, mirrored. No nudging:
    the two sides' distances and scores differ by rounding (1e-15), and a vote or a swap score
    that close to its threshold is a 1e-13 chance per decision."""
    config = RIG_CONFIGS[name]
    scene = RigScene(seed)
    n_sensors, n_joints = scene.geometry.sensor_positions.shape[0], 15
    engine = FusionStep(config, n_sensors, n_joints, scene.geometry)
    reference = FilterpyReference(config, n_sensors, n_joints, scene.geometry)
    seen = {"swapped": 0, "kept": 0, "by_facing": 0, "raised": 0, "fast": 0}
    for frame, group in enumerate(scene.frames(90)):
        expected = reference.step(group)
        result = engine.step(group)
        assert_same(result, expected, frame)
        seen["swapped"] += int(result.swapped.sum())
        seen["kept"] += int((~result.swapped).sum())
        no_pair_seen = ~group.valid[:, LEFT_RIGHT.ravel()].any(axis=1)
        seen["by_facing"] += int((no_pair_seen & result.swapped).sum())
        seen["raised"] += int((result.theta > config.theta_f).sum())
        seen["fast"] += int(result.fast.sum())
    assert seen["fast"] > 20
    if config.swap_correction:
        assert seen["swapped"] > 50 and seen["kept"] > 50 and seen["by_facing"] > 0
    if config.adaptive_theta:
        assert seen["raised"] > 50


def test_reference_covariance_is_isotropic():
    """The engine keeps one covariance per joint for all three axes; the reference's full
    per-joint covariance shows that this is exact: its axis blocks stay equal, uncoupled."""
    config = FusionConfig.preset("default")
    reference = FilterpyReference(config, 4, 3)
    for group in Scene(7, 4, 3).frames(60):
        reference.step(group)
    for kf in reference.filters:
        blocks = [kf.P[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] for a in range(3)]
        np.testing.assert_allclose(blocks[1], blocks[0], rtol=1e-12)
        np.testing.assert_allclose(blocks[2], blocks[0], rtol=1e-12)
        off_axis = kf.P.copy()
        for a in range(3):
            off_axis[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = 0.0
        assert np.abs(off_axis).max() == 0.0
