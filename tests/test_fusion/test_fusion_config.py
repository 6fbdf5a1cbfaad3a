"""FusionConfig: presets, validation, and the dict round trip."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion import PRESETS, FusionConfig, FusionError
from fusion.block import kernel_params


def test_presets_follow_the_method_table():
    assert set(PRESETS) == {"default", "paper"}
    paper, default = PRESETS["paper"], PRESETS["default"]
    assert paper.motion_model == "position" and default.motion_model == "constant_velocity"
    assert not paper.consensus_scoring and default.consensus_scoring
    assert (paper.inferred_gain, default.inferred_gain) == (1.0, 4.0)
    assert FusionConfig.preset("paper") == paper and FusionConfig() == default


def test_the_bone_projection_acts_in_default_only_and_a_config_can_turn_it_off():
    paper, default = PRESETS["paper"], PRESETS["default"]
    assert kernel_params(default, fusion_rules=True).bone_projection
    assert not kernel_params(paper, fusion_rules=True).bone_projection  # no coasting there
    off = FusionConfig(bone_projection=False)
    assert not kernel_params(off.with_preset("default"), fusion_rules=True).bone_projection
    assert not default.bone_projection_feedback
    assert (default.bone_length_source, default.bone_projection_sweeps) == ("sensors", 2)
    assert (default.bone_length_memory_frames, default.bone_length_clip_m) == (300.0, 0.1)
    assert default.bone_length_warmup_frames == 10


def test_presets_set_swap_correction_and_adaptive_theta():
    paper, default = PRESETS["paper"], PRESETS["default"]
    assert default.swap_correction and default.adaptive_theta
    assert not paper.swap_correction and not paper.adaptive_theta


def test_the_new_constants_have_their_documented_defaults():
    config = FusionConfig()
    assert (config.depth_noise_a, config.depth_noise_b, config.adaptive_theta_k) == (
        0.01,
        0.001,
        3.0,
    )
    assert config.gate_probability == 0.99
    assert config.gated_reinit_frames == 5 and isinstance(config.gated_reinit_frames, int)
    assert (config.gated_q_accel, config.gated_q_position) == (1.0, 0.03)


def test_method_constants_have_their_documented_defaults():
    config = FusionConfig()
    assert config.theta_f == 0.06
    assert config.r0 == 0.03**2
    assert config.l_min == 1e-6
    assert config.discontinuity_gain == 1.0
    assert config.nominal_dt_s == 1 / 30
    assert (config.confidence_weight_tracked, config.confidence_weight_inferred) == (1.0, 0.25)


def test_with_preset_keeps_every_other_constant():
    tuned = FusionConfig(q_accel=3.0, theta_f=0.08)
    paper = tuned.with_preset("paper")
    assert (paper.q_accel, paper.theta_f, paper.motion_model) == (3.0, 0.08, "position")


def test_an_unknown_preset_is_refused():
    with pytest.raises(FusionError, match="unknown fusion preset 'fast'"):
        FusionConfig.preset("fast")


@pytest.mark.parametrize("name", ["default", "paper"])
def test_presets_round_trip_through_a_dict(name):
    data = PRESETS[name].to_dict()
    assert all(isinstance(v, str | float | int | bool) for v in data.values())
    assert FusionConfig.from_dict(data) == PRESETS[name]


def test_from_dict_fills_missing_keys_and_widens_ints():
    config = FusionConfig.from_dict({"q_accel": 2, "consensus_scoring": False})
    assert config.q_accel == 2.0 and isinstance(config.q_accel, float)
    assert not config.consensus_scoring and config.r0 == FusionConfig().r0


def test_from_dict_refuses_unknown_keys():
    with pytest.raises(FusionError, match=r"unknown fusion config key.*q_acel"):
        FusionConfig.from_dict({"q_acel": 1.0})


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("q_accel", "1.0"),
        ("q_accel", True),
        ("consensus_scoring", 1),
        ("consensus_scoring", "yes"),
        ("motion_model", "kalman"),
        ("motion_model", 1),
        ("theta_f", None),
        ("gated_reinit_frames", 2.5),
        ("gated_reinit_frames", True),
        ("swap_correction", 1),
        ("bone_length_source", "median"),
        ("bone_projection_sweeps", 1.5),
    ],
)
def test_from_dict_refuses_wrong_types(key, value):
    with pytest.raises(FusionError, match=f"'{key}' must be"):
        FusionConfig.from_dict({key: value})


def test_from_dict_refuses_a_non_mapping():
    with pytest.raises(FusionError, match="must be a mapping"):
        FusionConfig.from_dict([("q_accel", 1.0)])


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("r0", 0.0),
        ("q_accel", -1.0),
        ("l_min", 0.0),
        ("l_min", 1.5),
        ("theta_f", float("inf")),
        ("nominal_dt_s", float("nan")),
        ("confidence_weight_inferred", -0.1),
        ("gate_probability", 0.0),
        ("gate_probability", 1.0),
        ("gated_reinit_frames", 0),
        ("depth_noise_a", -0.01),
        ("depth_noise_b", -1e-3),
        ("adaptive_theta_k", 0.0),
        ("gated_q_accel", 0.0),
        ("bone_projection_sweeps", -1),
        ("bone_length_warmup_frames", -1),
        ("bone_length_clip_m", 0.0),
        ("bone_length_memory_frames", 0.5),
    ],
)
def test_values_out_of_range_are_refused(key, value):
    with pytest.raises(FusionError, match=f"'{key}' must be"):
        FusionConfig(**{key: value})


def test_a_config_is_immutable():
    with pytest.raises(dataclasses.FrozenInstanceError):
        FusionConfig().r0 = 1.0  # type: ignore[misc]


positive = st.floats(min_value=1e-6, max_value=1e3, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(
    motion_model=st.sampled_from(["constant_velocity", "position"]),
    q_accel=positive,
    theta_f=positive,
    l_min=st.floats(min_value=1e-12, max_value=1.0),
    consensus_scoring=st.booleans(),
    inferred_gain=positive,
)
def test_any_valid_config_round_trips(**fields):
    config = FusionConfig(**fields)
    assert FusionConfig.from_dict(config.to_dict()) == config
