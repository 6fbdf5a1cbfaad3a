"""`run_block`'s output arrays are reused (`fusion.runner.OutputPool`) only once nobody holds
them: a kept result, a view of one or an Arrow array on its buffer stays as it was when
returned, whatever is fused after; a dropped one's memory is written again; a session cut
into blocks fuses to the same numbers whether its results are kept or dropped as it goes;
and a baseline's results hold read-only constants where it computes nothing."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pyarrow as pa
import pytest
from fusion_builders import RigScene

from fusion import BlockResult, FrameBlock, FusionConfig, FusionStep, make_method, runner
from fusion.baselines import CENTRE_KF_ABSENT, GATED_ABSENT, RAW_ABSENT, RAW_COMPUTED
from fusion.runner import OutputPool


@pytest.fixture(autouse=True)
def own_pool(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test with a pool of its own, empty, so no other test's arrays are in it."""
    monkeypatch.setattr(runner, "OUTPUTS", OutputPool(runner.OUTPUTS.max_bytes))


def scene_blocks(sizes: tuple[int, ...] = (40, 40, 40)) -> tuple[list[FrameBlock], RigScene]:
    """A rig recording of ``sum(sizes)`` frames cut into blocks of ``sizes``."""
    scene = RigScene(seed=3, hide_limbs=True)
    groups = list(scene.frames(sum(sizes)))
    blocks, start = [], 0
    for size in sizes:
        blocks.append(FrameBlock.from_groups(groups[start : start + size]))
        start += size
    return blocks, scene


def method(scene: RigScene) -> FusionStep:
    return FusionStep(FusionConfig(), len(scene.geometry.sensor_positions), 15, scene.geometry)


def copied(out: BlockResult) -> dict[str, np.ndarray]:
    return {name: np.array(values, copy=True) for name, values in out.as_dict().items()}


def assert_equal(out: BlockResult | dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> None:
    values = out.as_dict() if isinstance(out, BlockResult) else out
    for name, array in expected.items():
        np.testing.assert_array_equal(values[name], array, err_msg=name)


def test_kept_results_and_views_are_never_written_again() -> None:
    blocks, scene = scene_blocks()
    fusion = method(scene)
    first = fusion.run_block(blocks[0])
    first_values = copied(first)
    second = fusion.run_block(blocks[1])
    noise_view = second.noise[3:]  # the result itself dropped, a view of one array kept
    noise_values = noise_view.copy()
    del second
    arrow = pa.array(fusion.run_block(blocks[2]).d2.reshape(-1))  # only the Arrow array kept
    arrow_values = arrow.to_numpy(zero_copy_only=False).copy()
    for block in blocks * 3:  # fuse on, dropping every result
        fusion.run_block(block)
    assert_equal(first, first_values)
    np.testing.assert_array_equal(noise_view, noise_values)
    np.testing.assert_array_equal(arrow.to_numpy(zero_copy_only=False), arrow_values)


def test_a_dropped_result_is_written_again_and_a_shorter_block_gets_its_first_rows() -> None:
    blocks, scene = scene_blocks((40, 40, 25))
    fusion = method(scene)
    fusion.run_block(blocks[0])
    second = fusion.run_block(blocks[1])
    address = second.position.ctypes.data
    del second
    third = fusion.run_block(blocks[2])
    assert third.position.ctypes.data == address  # the dropped arrays, written again
    assert third.n_frames == 25 and third.d2.shape == (25, 5, 15)


def test_results_are_the_same_kept_or_dropped() -> None:
    """The numbers do not depend on reuse: blocks fused while every result is kept (every
    array fresh) equal blocks fused while each is dropped at once (arrays reused)."""
    blocks, scene = scene_blocks()
    fusion = method(scene)
    kept = [fusion.run_block(b) for b in blocks]
    expected = [copied(out) for out in kept]
    fusion = method(scene)
    for block, values in zip(blocks, expected, strict=True):
        assert_equal(copied(fusion.run_block(block)), values)


def test_the_pool_lets_the_oldest_go_past_its_size() -> None:
    pool = OutputPool(max_bytes=3 * block_bytes(40))
    held = [pool.take(40, 5, 15) for _ in range(5)]  # all in use: five fresh blocks
    addresses = [out.d2.ctypes.data for out in held]
    assert len(set(addresses)) == 5
    del held
    again = [pool.take(40, 5, 15) for _ in range(4)]
    # the three it still knew are written again, the two oldest were let go: one is fresh
    assert {out.d2.ctypes.data for out in again[:3]} == set(addresses[2:])
    assert again[3].d2.ctypes.data not in addresses[2:]
    other = pool.take(40, 4, 15)  # another rig never gets these
    assert other.d2.shape == (40, 4, 15)


@pytest.mark.parametrize(
    ("name", "absent"),
    [("average", RAW_ABSENT), ("centre_kf", CENTRE_KF_ABSENT), ("gated", GATED_ABSENT)],
)
def test_a_baseline_holds_constants_where_it_computes_nothing(
    name: str, absent: Mapping[str, object]
) -> None:
    """Every field a baseline does not compute is its absent value (NaN, 0, False) in a
    read-only array of no memory, in both entry points, and writing into one raises instead
    of changing a shared value; every other field is an array of its own."""
    blocks, scene = scene_blocks()
    method = make_method(name, FusionConfig(), 5, 15, geometry=scene.geometry)
    out = method.run_block(blocks[0])
    frame = method.step(blocks[1].group(0))
    for field, value in absent.items():
        for array in (getattr(out, field), getattr(frame, field)):
            assert not array.flags.writeable and not any(array.strides), field
            np.testing.assert_array_equal(array, np.full(array.shape, value), err_msg=field)
    for field in set(BlockResult._fields) - set(absent):
        array = getattr(out, field)
        assert array.flags.writeable and array.strides[0], field
    first = next(iter(absent))
    with pytest.raises(ValueError, match="read-only"):
        getattr(out, first)[0] = 1
    if name == "average":
        assert set(RAW_ABSENT) | set(RAW_COMPUTED) == set(BlockResult._fields)
        np.testing.assert_array_equal(out.fused_measurement, out.position)


def block_bytes(n_frames: int) -> int:
    """Bytes of one block's output arrays, 5 sensors and 15 joints."""
    return sum(a.nbytes for a in BlockResult.empty(n_frames, 5, 15))
