"""Every method through the kernel, both entry points, against oracles that share no code with
it: the filterpy reference (the proposed method), filterpy filters written here (``centre_kf``,
``gated``), plain numpy (the raw baselines), filterpy's RTS smoother (``smoothed``); and the
invariant that a session cut into blocks of any size fuses exactly as one stepped frame by frame.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from fusion_builders import RigScene, Scene, nudge_off_threshold
from scipy.stats import chi2
from test_fusion_smoother import filterpy_smoothed

from fusion import (
    METHOD_NAMES,
    BlockResult,
    FrameBlock,
    FrameGroup,
    FusionConfig,
    FusionError,
    FusionStep,
    StepResult,
    make_method,
)
from fusion.reference import FilterpyReference

FIELDS = tuple(f.name for f in dataclasses.fields(StepResult))
DISCRETE = ("vote", "fast", "reinitialised", "swapped")
CONFIG = FusionConfig()


def blocks_of(groups: list[FrameGroup], sizes: list[int]) -> list[FrameBlock]:
    """``groups`` cut into consecutive blocks of ``sizes`` (the last takes the rest)."""
    blocks, start = [], 0
    for size in [*sizes, len(groups)]:
        if start < len(groups):
            blocks.append(FrameBlock.from_groups(groups[start : start + size]))
            start += size
    return blocks


def block_frames(method: Any, groups: list[FrameGroup], sizes: list[int]) -> list[StepResult]:
    """Every frame's result of ``method`` fed ``groups`` through ``run_block`` in ``sizes``."""
    results = []
    for block in blocks_of(groups, sizes):
        out = method.run_block(block)
        assert isinstance(out, BlockResult) and out.n_frames == block.n_frames
        results += [out.frame(k) for k in range(out.n_frames)]
    return results


def assert_same(result: StepResult, expected: StepResult, frame: int, exact: bool = False) -> None:
    assert result.t_ns == expected.t_ns, frame
    assert result.dt_s == pytest.approx(expected.dt_s, rel=1e-12), frame
    for name in FIELDS[2:]:
        got, want = getattr(result, name), getattr(expected, name)
        message = f"{name}, frame {frame}"
        if exact or name in DISCRETE:
            np.testing.assert_array_equal(got, want, err_msg=message)
        else:
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=message)


def scene(name: str) -> tuple[list[FrameGroup], object]:
    """A recording for method ``name`` and the geometry to build it with: the turning body on
    the paper's rig for the methods with swap correction, the random scene for the others."""
    if name in ("default", "default_noswap", "smoothed"):
        rig_scene = RigScene(6)
        return list(rig_scene.frames(90)), rig_scene.geometry
    return list(Scene(8, 4, 6).frames(120)), None


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_blocks_of_any_size_fuse_exactly_as_steps(name):
    groups, geometry = scene(name)
    n_sensors, n_joints = groups[0].valid.shape
    stepped = make_method(name, CONFIG, n_sensors, n_joints, geometry=geometry)
    blocked = make_method(name, CONFIG, n_sensors, n_joints, geometry=geometry)
    expected = [stepped.step(group) for group in groups]
    results = block_frames(blocked, groups, [1, 7, 1, 30, 2])
    assert len(results) == len(expected)
    for frame, (result, want) in enumerate(zip(results, expected, strict=True)):
        assert_same(result, want, frame, exact=True)  # one kernel: to the bit


@pytest.mark.parametrize("name", ["default", "default_noswap", "paper"])
def test_run_block_matches_filterpy_reference(name):
    rig_scene = RigScene(7)
    groups = list(rig_scene.frames(90))
    method = make_method(name, CONFIG, 5, 15, geometry=rig_scene.geometry)
    assert isinstance(method, FusionStep)
    reference = FilterpyReference(method.config, 5, 15, rig_scene.geometry)
    results = block_frames(method, groups, [40, 25])
    for frame, (group, result) in enumerate(zip(groups, results, strict=True)):
        assert_same(result, reference.step(group), frame)
    fast = sum(int(r.fast.sum()) for r in results)
    swapped = sum(int(r.swapped.sum()) for r in results)
    assert fast > 20
    assert (swapped > 50) == (name == "default")


@pytest.mark.parametrize("seed", [1, 2])
def test_run_block_matches_filterpy_reference_on_the_random_scene(seed):
    config = dataclasses.replace(CONFIG, discontinuity_gain=2.0)
    method, reference = FusionStep(config, 5, 10), FilterpyReference(config, 5, 10)
    results = []
    for frame, group in enumerate(Scene(seed, 5, 10).frames(120)):
        nudge_off_threshold(group, method.state.position, config.theta_f)
        expected = reference.step(group)
        result = method.run_block(FrameBlock.from_groups([group])).frame(0)
        assert_same(result, expected, frame)
        results.append(result)
    assert sum(int(r.reinitialised.sum()) for r in results) > 10


def observed(group: FrameGroup) -> np.ndarray:
    """(S, J) the observations, written out: valid, tracked at all, finite."""
    finite = np.isfinite(group.positions).all(axis=2)
    return group.valid & (group.tracking_state != 0) & finite


@pytest.mark.parametrize("name", ["centre", "average", "confidence_average"])
def test_raw_baselines_match_numpy(name):
    groups, _ = scene(name)
    method = make_method(name, CONFIG, 4, 6, reference=2)
    for frame, result in enumerate(block_frames(method, groups, [50])):
        group = groups[frame]
        seen = observed(group)
        if name == "centre":
            weights = np.zeros(seen.shape)
            weights[2] = 1.0
        elif name == "average":
            weights = np.ones(seen.shape)
        else:
            weights = np.where(group.tracking_state == 1, 0.25, 1.0)
        weights = np.where(seen, weights, 0.0)
        total = weights.sum(axis=0)
        points = np.where(seen[..., None], group.positions, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = (weights[..., None] * points).sum(axis=0) / total[:, None]
        mean[total == 0] = np.nan
        np.testing.assert_allclose(result.position, mean, rtol=1e-12, err_msg=str(frame))
        np.testing.assert_array_equal(result.fused_measurement, result.position)
        for field in ("d2", "noise", "fused_noise", "velocity", "position_variance"):
            assert np.isnan(getattr(result, field)).all(), field
        assert not result.vote.any() and not result.fast.any() and not result.swapped.any()


class FilterpyJoints:
    """One filterpy KalmanFilter per joint with the fusion step's motion model, clock and
    (re)initialisation, fed fixed-noise measurements: the oracle of ``centre_kf`` and
    ``gated``."""

    def __init__(self, config: FusionConfig, n_joints: int) -> None:
        self.config = config
        self.filters = []
        for _ in range(n_joints):
            kf = KalmanFilter(dim_x=6, dim_z=3)
            kf.H = np.zeros((3, 6))
            kf.H[[0, 1, 2], [0, 2, 4]] = 1.0
            self.filters.append(kf)
        self.last_seen: list[int | None] = [None] * n_joints
        self.last_t: int | None = None

    def predict(self, t_ns: int) -> float:
        last, self.last_t = self.last_t, t_ns
        dt = self.config.nominal_dt_s if last is None or t_ns <= last else (t_ns - last) / 1e9
        F = np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))
        Q = Q_continuous_white_noise(
            dim=2, dt=dt, spectral_density=self.config.q_accel, block_size=3
        )
        for kf in self.filters:
            kf.predict(F=F, Q=Q)
        return dt

    def due(self, joint: int, t_ns: int, seen: bool) -> bool:
        """Record a sighting; whether the joint restarts (first seen or unseen too long)."""
        if not seen:
            return False
        last, self.last_seen[joint] = self.last_seen[joint], t_ns
        return last is None or t_ns - last > round(self.config.reinit_after_s * 1e9)

    def correct(self, joint: int, z: np.ndarray, r: float, restart: bool) -> np.ndarray:
        """Restart at ``z`` or update with it (noise ``r`` I3); the innovation (NaN if restart)."""
        kf = self.filters[joint]
        if restart:
            kf.x = np.array([z[0], 0.0, z[1], 0.0, z[2], 0.0])[:, None]
            kf.P = np.diag(
                [self.config.initial_position_variance, self.config.initial_velocity_variance] * 3
            )
            return np.full(3, np.nan)
        kf.update(z, R=r * np.eye(3))
        return kf.y.ravel()

    def assert_estimate(self, result: StepResult, frame: int) -> None:
        for joint, kf in enumerate(self.filters):
            if self.last_seen[joint] is None:
                assert np.isnan(result.position[joint]).all()
                continue
            x = kf.x.ravel()
            message = f"joint {joint}, frame {frame}"
            np.testing.assert_allclose(
                result.position[joint], x[0::2], rtol=1e-9, atol=1e-12, err_msg=message
            )
            np.testing.assert_allclose(
                result.velocity[joint], x[1::2], rtol=1e-9, atol=1e-9, err_msg=message
            )
            assert result.position_variance[joint] == pytest.approx(kf.P[0, 0], rel=1e-9), message
            assert result.velocity_variance[joint] == pytest.approx(kf.P[1, 1], rel=1e-9), message
            assert result.position_velocity_covariance[joint] == pytest.approx(kf.P[0, 1], rel=1e-9)


def test_centre_kf_matches_filterpy():
    groups, _ = scene("centre_kf")
    method = make_method("centre_kf", CONFIG, 4, 6, reference=1)
    oracle = FilterpyJoints(CONFIG, 6)
    restarts = 0
    for frame, result in enumerate(block_frames(method, groups, [33, 33])):
        group = groups[frame]
        seen = observed(group)[1]
        assert result.dt_s == pytest.approx(oracle.predict(group.t_ns), rel=1e-12)
        for joint in range(6):
            due = oracle.due(joint, group.t_ns, bool(seen[joint]))
            assert result.reinitialised[joint] == due
            restarts += due
            if seen[joint]:
                z = group.positions[1, joint]
                innovation = oracle.correct(joint, z, CONFIG.r0, due)
                np.testing.assert_allclose(result.innovation[joint], innovation, atol=1e-12)
                np.testing.assert_array_equal(result.fused_measurement[joint], z)
                assert result.noise[1, joint] == result.fused_noise[joint] == CONFIG.r0
            else:
                assert np.isnan(result.innovation[joint]).all() and np.isnan(result.noise[1, joint])
        assert np.isnan(np.delete(result.noise, 1, axis=0)).all()
        oracle.assert_estimate(result, frame)
    assert restarts > 6  # first sightings, and joint 0 after its gap


def test_gated_matches_filterpy():
    config = FusionConfig(gated_q_accel=3.0, gated_reinit_frames=2, gate_probability=0.95)
    groups, _ = scene("gated")
    method = make_method("gated", config, 4, 6)
    oracle = FilterpyJoints(dataclasses.replace(config, q_accel=config.gated_q_accel), 6)
    gate = chi2.ppf(config.gate_probability, 3)
    rejected_in_a_row = np.zeros(6, dtype=int)
    counts = {"rejected": 0, "lost": 0}
    for frame, result in enumerate(block_frames(method, groups, [64])):
        group = groups[frame]
        seen = observed(group)
        oracle.predict(group.t_ns)
        for joint in range(6):
            kf, mine = oracle.filters[joint], seen[:, joint]
            due = oracle.due(joint, group.t_ns, bool(mine.any()))
            predicted, variance = (kf.H @ kf.x).ravel(), kf.P[0, 0] + config.r0
            d2 = np.full(4, np.nan)
            if not due:
                offsets = group.positions[:, joint] - predicted
                d2[mine] = (offsets[mine] ** 2).sum(axis=1) / variance
            inside = d2 <= gate
            if inside.any() or due:
                rejected_in_a_row[joint] = 0
            elif mine.any():
                rejected_in_a_row[joint] += 1
            lost = rejected_in_a_row[joint] >= config.gated_reinit_frames
            if lost:
                rejected_in_a_row[joint] = 0
                counts["lost"] += 1
            restart = due or lost
            accepted = inside | (mine & restart)
            counts["rejected"] += int((mine & ~accepted).sum())
            message = f"joint {joint}, frame {frame}"
            np.testing.assert_allclose(result.d2[:, joint], d2, rtol=1e-9, err_msg=message)
            noise = np.where(accepted, config.r0, np.where(mine, np.inf, np.nan))
            np.testing.assert_array_equal(result.noise[:, joint], noise, err_msg=message)
            assert result.reinitialised[joint] == restart, message
            if accepted.any():
                z = group.positions[accepted, joint].mean(axis=0)
                r = config.r0 / accepted.sum()
                innovation = oracle.correct(joint, z, r, restart)
                np.testing.assert_allclose(result.fused_measurement[joint], z, rtol=1e-12)
                assert result.fused_noise[joint] == pytest.approx(r, rel=1e-12)
                np.testing.assert_allclose(result.innovation[joint], innovation, atol=1e-12)
            else:
                assert np.isnan(result.fused_measurement[joint]).all()
        oracle.assert_estimate(result, frame)
    assert counts["rejected"] > 10 and counts["lost"] > 0


def test_smoothed_run_block_then_finish_matches_filterpy_rts():
    config = FusionConfig()
    groups = list(Scene(2, 4, 5).frames(80))
    method = make_method("smoothed", config, 4, 5)
    forward = block_frames(method, groups, [10, 45])
    track = method.finish()
    position, velocity, variance = filterpy_smoothed(config, groups)
    np.testing.assert_allclose(track.position, position, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(track.velocity, velocity, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(track.position_variance, variance, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(track.position[-1], forward[-1].position)


def test_frame_block_from_groups_and_back():
    groups = list(Scene(3, 3, 4).frames(5))
    block = FrameBlock.from_groups(groups)
    assert block.n_frames == 5 and block.positions.shape == (5, 3, 4, 3)
    assert block.t_ns.dtype == np.int64 and block.tracking_state.dtype == np.uint8
    for k, group in enumerate(groups):
        again = block.group(k)
        assert again.t_ns == group.t_ns
        np.testing.assert_array_equal(again.positions, group.positions)
        np.testing.assert_array_equal(again.valid, group.valid)
    with pytest.raises(FusionError, match="at least one"):
        FrameBlock.from_groups([])


def test_block_result_fields_by_name_and_frames_as_step_results():
    groups = list(Scene(4, 3, 4).frames(6))
    out = make_method("default", CONFIG, 3, 4).run_block(FrameBlock.from_groups(groups))
    assert out._fields == FIELDS
    fields = out.as_dict()
    assert fields["position"] is out.position and out.position.shape == (6, 4, 3)
    assert out.vote.shape == (6, 3, 4) and out.vote.dtype == np.int8
    assert out.swapped.shape == (6, 3) and out.fast.dtype == np.bool_
    frame = out.frame(4)
    assert frame.t_ns == groups[4].t_ns and isinstance(frame.t_ns, int)
    assert isinstance(frame.dt_s, float) and frame.dt_s == out.dt_s[4]
    np.testing.assert_array_equal(frame.noise, out.noise[4])


def test_a_block_of_the_wrong_shape_is_refused():
    method = make_method("default", CONFIG, 3, 4)
    block = FrameBlock.from_groups(list(Scene(4, 2, 4).frames(3)))
    with pytest.raises(FusionError, match="built for"):
        method.run_block(block)


def test_blocks_in_other_dtypes_and_layouts_are_taken_as_their_values():
    groups = list(Scene(5, 3, 4).frames(8))
    block = FrameBlock.from_groups(groups)
    odd = FrameBlock(
        t_ns=block.t_ns.astype(np.int32) if block.t_ns.max() < 2**31 else block.t_ns,
        positions=np.asfortranarray(block.positions),
        tracking_state=block.tracking_state.astype(np.int64),
        valid=block.valid.copy(),
    )
    odd.valid.flags.writeable = False
    expected = make_method("paper", CONFIG, 3, 4).run_block(block)
    result = make_method("paper", CONFIG, 3, 4).run_block(odd)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(result, name), getattr(expected, name), err_msg=name)


def test_step_results_own_their_arrays_across_the_output_pool():
    # step() hands out rows of a shared output pool: no two results may overlap, across pools
    method = make_method("default", CONFIG, 3, 4)
    results = [method.step(group) for group in Scene(6, 3, 4).frames(70)]
    for first, second in itertools.pairwise(results):
        for name in ("position", "noise", "vote", "fast"):
            assert not np.shares_memory(getattr(first, name), getattr(second, name))
