"""The recorder's one-pass derivation of what each sensor's observations show
(`kinlog.record.derive`), checked against the numpy definitions it replaced (kept here as
the oracle), bit for bit, on chunks with every special value, and by hand."""

from __future__ import annotations

import numpy as np
import pytest

from kinlog.record.blueprint import SENSOR_RADIUS_FULL, SENSOR_RADIUS_MIN
from kinlog.record.derive import QUANTITIES, Diagnostics, derive
from kinlog.record.recorder import NOISE_SD_CAP_CM

# -- the numpy definitions (the recorder's code before `derive`) ---------------------------


def observation_weights(noise: np.ndarray) -> np.ndarray:
    """Inverse noise over its sum over the sensors; NaN unobserved or nobody observed."""
    with np.errstate(divide="ignore", invalid="ignore"):
        information = np.where(np.isfinite(noise) & (noise > 0), 1.0 / noise, 0.0)
        total = information.sum(axis=-2, keepdims=True)
        weights = information / total
    weights[~np.isfinite(noise)] = np.nan
    return np.where(total > 0, weights, np.nan)


def weight_radius(weight: np.ndarray) -> np.ndarray:
    share = np.nan_to_num(np.clip(weight, 0.0, 1.0), nan=0.0)
    return (SENSOR_RADIUS_MIN + (SENSOR_RADIUS_FULL - SENSOR_RADIUS_MIN) * share).astype(np.float32)


def noise_sd_cm(noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore"):
        sd = 100 * np.sqrt(noise)
        capped = sd > NOISE_SD_CAP_CM
    return np.where(capped, NOISE_SD_CAP_CM, sd), capped


def sensor_major(values: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.swapaxes(values, 0, 1), dtype=np.float64)


def oracle(chunk: dict[str, np.ndarray], mirror: np.ndarray) -> dict[str, np.ndarray]:
    noise, swapped = chunk["noise"], chunk["swapped"]
    weights = observation_weights(noise)
    by_point = np.where(swapped[:, :, None], weights[:, :, mirror], weights)
    positions = np.swapaxes(chunk["positions"], 0, 1)
    sd_cm, capped = noise_sd_cm(noise)
    vote = chunk["vote"].astype(np.float64)
    cast = (vote != 0) & np.isfinite(noise)
    discontinuous = cast & ((vote > 0) != chunk["fast"][:, None, :])
    seen = np.isfinite(noise)
    with np.errstate(invalid="ignore", divide="ignore"):
        shares = [mask.sum(axis=2) / seen.sum(axis=2) for mask in (capped, discontinuous)]
    per_sensor = {"weight": weights, "noise": sd_cm, "d2": chunk["d2"], "vote": vote,
                  "theta": 100 * chunk["theta"], "tracking_state": chunk["tracking"]}  # fmt: skip
    return {
        "observed": np.swapaxes(chunk["valid"], 0, 1) & np.isfinite(positions).all(axis=-1),
        "radii": np.swapaxes(weight_radius(by_point), 0, 1),
        "quantities": np.stack([sensor_major(per_sensor[q]) for q in QUANTITIES]),
        "capped": np.swapaxes(capped, 0, 1),
        "swapped": sensor_major(swapped),
        "shares": np.stack(shares),
    }


def a_chunk(seed: int, n: int = 40, sensors: int = 4, joints: int = 6) -> dict[str, np.ndarray]:
    """A chunk with every special value: NaN, infinite, zero and negative noise, noise above
    the cap, sensors that observe nothing, NaN positions, all votes, swaps."""
    rng = np.random.default_rng(seed)
    shape = (n, sensors, joints)
    noise = rng.choice([1e-4, 9e-4, 4e-3, 0.05, 0.2, 900.0, 0.0, -1e-3, np.nan, np.inf],
                       size=shape) * rng.uniform(0.5, 2.0, shape)  # fmt: skip
    noise[3] = np.nan  # nobody observed anything
    noise[4, 1] = np.inf  # one sensor gated out everywhere: capped, not seen
    positions = rng.normal(size=(*shape, 3))
    positions[rng.random(shape) < 0.1, rng.integers(0, 3)] = np.nan
    return {
        "positions": positions,
        "valid": rng.random(shape) < 0.85,
        "noise": noise,
        "swapped": rng.random((n, sensors)) < 0.3,
        "tracking": rng.integers(0, 3, shape).astype(np.uint8),
        "vote": rng.integers(-1, 2, shape).astype(np.int8),
        "fast": rng.random((n, joints)) < 0.5,
        "d2": rng.exponential(2.0, shape),
        "theta": rng.uniform(0, 0.2, shape),
    }


def diagnostics_of(chunk: dict[str, np.ndarray]) -> Diagnostics:
    return Diagnostics(chunk["tracking"], chunk["vote"], chunk["fast"], chunk["d2"],
                       chunk["theta"])  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_derive_is_the_numpy_definitions_bit_for_bit(seed: int) -> None:
    chunk = a_chunk(seed)
    mirror = np.array([0, 2, 1, 4, 3, 5])
    got = derive(chunk["positions"], chunk["valid"], chunk["noise"], chunk["swapped"], mirror,
                 NOISE_SD_CAP_CM, diagnostics_of(chunk))._asdict()  # fmt: skip
    expected = oracle(chunk, mirror)
    assert set(got) == set(expected)
    for name, want in expected.items():
        assert got[name].shape == want.shape, name
        assert got[name].dtype == want.dtype, name
        assert np.array_equal(got[name], want, equal_nan=want.dtype.kind == "f"), name
    assert np.isinf(got["shares"][0, 4, 1])  # k capped of 0 seen, as numpy divides
    # the recorder's frames with a capped flag: a capped share above 0
    assert np.array_equal(got["shares"][0] > 0, np.swapaxes(got["capped"].any(axis=2), 0, 1))


def test_derive_by_hand_and_without_diagnostics() -> None:
    # one frame, two sensors, one joint: noise 1 and 3 (cm^2 scale is irrelevant here):
    # weights 3/4 and 1/4; sd 100 cm and 173 cm, both above the 30 cm cap
    chunk = {"positions": np.array([[[[0.0, 1.0, 2.0]], [[np.nan, 0.0, 0.0]]]]),
             "valid": np.array([[[True], [True]]]), "noise": np.array([[[1.0], [3.0]]]),
             "swapped": np.array([[False, False]])}  # fmt: skip
    out = derive(**chunk, mirror=np.array([0]), cap_cm=NOISE_SD_CAP_CM)
    assert out.observed[:, 0, 0].tolist() == [True, False]
    span = SENSOR_RADIUS_FULL - SENSOR_RADIUS_MIN
    assert out.radii[:, 0, 0].tolist() == [
        np.float32(SENSOR_RADIUS_MIN + span * 0.75),
        np.float32(SENSOR_RADIUS_MIN + span * 0.25),
    ]
    assert out.quantities.size == 0 and out.shares.size == 0  # diagnostics off: not derived
    full = derive(**chunk, mirror=np.array([0]), cap_cm=NOISE_SD_CAP_CM,
                  diagnostics=Diagnostics(np.ones((1, 2, 1), np.uint8), np.array([[[1], [-1]]]),
                                          np.array([[False]]), np.ones((1, 2, 1)),
                                          np.full((1, 2, 1), 0.05)))  # fmt: skip
    weight, sd, _, vote, theta, _ = full.quantities[:, :, 0, 0]
    assert weight.tolist() == [0.75, 0.25] and vote.tolist() == [1.0, -1.0]
    assert sd.tolist() == [NOISE_SD_CAP_CM, NOISE_SD_CAP_CM] and full.capped.all()
    assert theta.tolist() == [5.0, 5.0]
    # the joint is slow: sensor 0 voted "moved" (discontinuous), sensor 1 "still" (not)
    assert full.shares[1, 0].tolist() == [1.0, 0.0] and full.shares[0, 0].tolist() == [1.0, 1.0]


def test_derive_refuses_shapes_that_do_not_match() -> None:
    """The compiled pass checks no index, so `derive` checks the shapes first."""
    chunk = a_chunk(0)
    with pytest.raises(ValueError, match="swapped is"):
        derive(chunk["positions"], chunk["valid"], chunk["noise"], chunk["swapped"][:, :2],
               np.arange(6), NOISE_SD_CAP_CM)  # fmt: skip
    with pytest.raises(ValueError, match="mirror names a joint outside"):
        derive(chunk["positions"], chunk["valid"], chunk["noise"], chunk["swapped"],
               np.array([0, 1, 2, 3, 4, 6]), NOISE_SD_CAP_CM)  # fmt: skip
    short = diagnostics_of(chunk)._replace(fast=chunk["fast"][:, :3])
    with pytest.raises(ValueError, match="fast is"):
        derive(chunk["positions"], chunk["valid"], chunk["noise"], chunk["swapped"],
               np.arange(6), NOISE_SD_CAP_CM, short)  # fmt: skip
