"""Properties of the filtered methods over random sequences (hypothesis): whatever the masks,
NaNs, tracking states, timestamps and rig (swap correction and adaptive theta on or off), the
state stays finite and P symmetric positive definite, and no-observation entries stay out."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from fusion import (
    CentreKF,
    FrameGroup,
    FusionConfig,
    FusionStep,
    Gated,
    KernelMethod,
    SensorGeometry,
)

PRESETS = st.sampled_from([FusionConfig.preset("default"), FusionConfig.preset("paper")])


@st.composite
def sequences(draw: st.DrawFn) -> list[FrameGroup]:
    """Up to 12 groups of up to 4 sensors x 6 joints: random positions, validity (NaN where
    invalid) and tracking states, and steps from -10 ms to 0.8 s (repeats, reversals, gaps
    beyond reinit_after_s)."""
    n_sensors, n_joints = draw(st.integers(1, 4)), draw(st.integers(1, 6))
    n_frames = draw(st.integers(1, 12))
    shape = (n_frames, n_sensors, n_joints)
    coordinate = st.floats(-3.0, 3.0, allow_nan=False)
    positions = draw(hnp.arrays(np.float64, (*shape, 3), elements=coordinate))
    valid = draw(hnp.arrays(np.bool_, shape))
    states = draw(hnp.arrays(np.uint8, shape, elements=st.integers(0, 2)))
    steps = draw(
        st.lists(st.integers(-10_000_000, 800_000_000), min_size=n_frames, max_size=n_frames)
    )
    positions[~valid] = np.nan
    times = np.cumsum(steps)
    return [FrameGroup(int(t), positions[k], states[k], valid[k]) for k, t in enumerate(times)]


def assert_filter_sound(method: KernelMethod) -> None:
    assert np.isfinite(method.state.position).all() and np.isfinite(method.state.velocity).all()
    covariances = method.covariances()
    np.testing.assert_array_equal(covariances, covariances.transpose(0, 2, 1))
    assert (np.linalg.eigvalsh(covariances) > 0).all()


@st.composite
def geometries(draw: st.DrawFn, n_sensors: int, n_joints: int) -> SensorGeometry | None:
    """A random rig, if ``n_joints`` >= 4 (a torso is 4 joints), else None: sensors anywhere
    within 5 m, looking any way, random disjoint left/right pairs and a random torso."""
    if n_joints < 4:
        return None
    joints = draw(st.permutations(range(n_joints)))
    n_pairs = draw(st.integers(0, n_joints // 2))
    coordinate = st.floats(-5.0, 5.0, allow_nan=False)
    positions = draw(hnp.arrays(np.float64, (n_sensors, 3), elements=coordinate))
    axes = draw(hnp.arrays(np.float64, (n_sensors, 3), elements=coordinate))
    axes[np.linalg.norm(axes, axis=1) < 1e-3] = [0.0, 0.0, 1.0]
    torso = draw(st.permutations(range(n_joints)))[:4]
    return SensorGeometry(np.reshape(joints[: 2 * n_pairs], (-1, 2)), torso, positions, axes)


def relabelled(
    mask: np.ndarray, swapped: np.ndarray, geometry: SensorGeometry | None
) -> np.ndarray:
    """(S, J) ``mask`` with the swapped sensors' paired columns exchanged."""
    mask = mask.copy()
    if geometry is not None:
        left, right = geometry.left_right.T
        for sensor in np.flatnonzero(swapped):
            mask[sensor, left], mask[sensor, right] = mask[sensor, right], mask[sensor, left]
    return mask


@settings(max_examples=80, deadline=None)
@given(config=PRESETS, groups=sequences(), data=st.data())
def test_fusion_state_stays_finite_and_p_positive_definite(config, groups, data):
    n_sensors, n_joints = groups[0].valid.shape
    geometry = data.draw(geometries(n_sensors, n_joints))
    step = FusionStep(config, n_sensors, n_joints, geometry)
    ever_seen = np.zeros(n_joints, dtype=bool)
    for group in groups:
        result = step.step(group)
        assert_filter_sound(step)
        if geometry is None or not config.swap_correction:
            assert not result.swapped.any()
        observed = relabelled(group.valid & (group.tracking_state > 0), result.swapped, geometry)
        ever_seen |= observed.any(axis=0)
        voted = result.vote != 0
        np.testing.assert_array_equal(np.isfinite(result.theta), voted)
        assert (result.theta[voted] >= config.theta_f).all()
        np.testing.assert_array_equal(np.isfinite(result.noise), observed)
        # a recovered joint voted (it had a prediction) before it restarted
        restarted_unscored = result.reinitialised & ~result.recovered
        np.testing.assert_array_equal(result.vote != 0, observed & ~restarted_unscored)
        assert (result.noise[observed] > 0).all()
        np.testing.assert_array_equal(np.isfinite(result.fused_noise), observed.any(axis=0))
        # an estimate where observed now, or predicted (within the coasting horizon, with
        # skeleton-aware coasting; whenever ever seen, without)
        assert not (result.predicted & ~ever_seen).any()
        estimated = observed.any(axis=0) | result.predicted
        np.testing.assert_array_equal(np.isfinite(result.position).all(axis=1), estimated)
        if not config.skeleton_coasting:
            np.testing.assert_array_equal(estimated, ever_seen)


@settings(max_examples=30, deadline=None)
@given(config=PRESETS, groups=sequences(), method=st.sampled_from([CentreKF, Gated]))
def test_baseline_filter_state_stays_finite_and_p_positive_definite(config, groups, method):
    n_sensors, n_joints = groups[0].valid.shape
    step = method(config, n_sensors, n_joints)
    for group in groups:
        result = step.step(group)
        assert_filter_sound(step)
        observed = group.valid & (group.tracking_state > 0)
        if method is Gated:  # every observation is accepted (r0) or rejected (weight zero)
            np.testing.assert_array_equal(~np.isnan(result.noise), observed)
            assert np.isin(result.noise[observed], [config.r0, np.inf]).all()
