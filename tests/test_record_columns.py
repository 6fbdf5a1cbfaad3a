"""The recorder's Rerun columns, built as Arrow arrays on the numpy values, equal what Rerun's
own archetype path makes of the same data (Arrow type and every value), and its array helpers
(the compiled `compact` and `errors` too) equal the numpy definitions they replace, bit for bit
(the error's mean to a few ulp: numpy sums pairwise)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from kinlog.record.derive import compact, errors
from kinlog.record.layout import (
    PresentPoints,
    present_points,
    scalar_columns,
    skeleton_columns,
    time_indexes,
)
from kinlog.record.recorder import vector_norm


def arrays(columns: Any) -> dict[str, pa.Array]:
    """Each column's Arrow list array by component name."""
    return {c.component_descriptor().component: c.as_arrow_array() for c in columns}


def same(ours: pa.ListArray, theirs: pa.ListArray) -> bool:
    """One Arrow type, the same rows (offsets, nulls) and the same values bit for bit (NaN
    equal to NaN, which ``pa.Array.equals`` does not count)."""

    def values(a: pa.ListArray) -> np.ndarray:
        flat = a.flatten()
        if pa.types.is_fixed_size_list(flat.type):
            flat = flat.flatten()
        return np.asarray(flat.to_numpy(zero_copy_only=False))

    return (
        ours.type == theirs.type
        and ours.null_count == theirs.null_count == 0
        and np.array_equal(ours.offsets.to_numpy(), theirs.offsets.to_numpy())
        and np.array_equal(values(ours).view(np.uint8), values(theirs).view(np.uint8))
    )


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int8, np.uint8, bool])
def test_scalar_columns_equal_rerun_scalars_columns(dtype: type) -> None:
    rng = np.random.default_rng(3)
    values = (rng.standard_normal((7, 4)) * 10).astype(dtype)
    if np.issubdtype(dtype, np.floating):
        values[2, 1] = np.nan  # NaN stays a value, as in Rerun's batch
    strided = np.repeat(values[:, None, :], 3, axis=1)[:, 1]  # a sensor's slice: not contiguous
    for given in (values, strided):
        ours = arrays(scalar_columns(given))
        theirs = arrays(rr.Scalars.columns(scalars=np.asarray(given, dtype=np.float64)))
        assert ours.keys() == theirs.keys()
        for name, array in theirs.items():
            assert same(ours[name], array), name


def test_scalar_columns_refuse_a_flat_array() -> None:
    with pytest.raises(ValueError, match="frames, series"):
        scalar_columns(np.zeros(5))


@pytest.mark.parametrize("with_radii", [False, True])
def test_skeleton_columns_equal_points3d_columns_partitioned(with_radii: bool) -> None:
    rng = np.random.default_rng(5)
    n, n_joints = 6, 4
    points = rng.standard_normal((n, n_joints, 3))
    present = rng.random((n, n_joints)) < 0.6
    present[3] = False  # a frame without a point: an empty row, not a dropped one
    radii = rng.random((n, n_joints)) if with_radii else None
    columns = skeleton_columns(points, present, 7, radii)
    # the definition: the present points frame by frame, their joint index as keypoint id
    keypoints = np.nonzero(present)[1]
    expected = rr.Points3D.columns(
        positions=points[present],
        keypoint_ids=keypoints,
        class_ids=np.full(len(keypoints), 7),
        radii=None if radii is None else radii[present],
    ).partition(present.sum(axis=1))
    ours, theirs = arrays(columns), arrays(expected)
    assert ours.keys() == theirs.keys()
    for name, array in theirs.items():
        assert same(ours[name], array), name
    assert ours["Points3D:positions"][3].as_py() == []


def test_vector_norm_is_numpy_norm_bit_for_bit() -> None:
    rng = np.random.default_rng(8)
    for dtype in (np.float32, np.float64):
        v = rng.standard_normal((64, 5, 25, 3)) * rng.uniform(1e-3, 10, (64, 5, 25, 3))
        v = v.astype(dtype)
        v[0, 0, 0, 1], v[1, 0, 0, 2] = np.nan, np.inf
        ours, theirs = vector_norm(v), np.linalg.norm(v, axis=-1)
        assert ours.dtype == theirs.dtype
        assert np.array_equal(ours.view(np.uint8), theirs.view(np.uint8))  # same bits, NaN too


def bits(a: np.ndarray | None) -> tuple[object, ...]:
    """An array's dtype, shape and bytes (NaN equal to itself), or None."""
    return (None,) if a is None else (a.dtype, a.shape, np.ascontiguousarray(a).tobytes())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compact_is_present_points_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, n_joints = 300, 25
    points = rng.standard_normal((n, 2, n_joints, 3))[:, 1]  # a sensor's slice: strided
    points[5, 3, 1], points[6, 0, 2], points[7, 2, 0] = np.nan, np.inf, -np.inf
    present = rng.random((n, n_joints)) < 0.8
    present[10], present[11] = False, True  # a frame of no points, one of all
    present[5, 3] = True  # a present point that is not finite stays (as points[present] keeps it)
    radii = rng.random((n, n_joints))  # float64: compared as the float32 Rerun sends
    finite = np.isfinite(points).all(axis=-1)
    cases = [((points, present, radii), (points, present, radii)),
             ((points, present), (points, present)),
             ((points,), (points, finite)),  # no mask: the finite points
             ((points[:0],), (points[:0], finite[:0]))]  # fmt: skip
    for ours_args, numpy_args in cases:
        ours, theirs = compact(*ours_args), present_points(*numpy_args)
        for field, a, b in zip(PresentPoints._fields, ours, theirs, strict=True):
            assert bits(a) == bits(b), field
    # and the columns are the archetype's (test_skeleton_columns_equal_points3d_columns_...)
    assert compact(points).offsets[-1] == finite.sum()


def test_compact_by_hand() -> None:
    points = np.arange(2 * 3 * 3, dtype=np.float64).reshape(2, 3, 3)
    points[0, 1, 0] = np.nan
    kept = compact(points)
    assert kept.offsets.tolist() == [0, 2, 5]
    assert kept.joint_ids.tolist() == [0, 2, 0, 1, 2]
    assert kept.values.tolist() == [[0, 1, 2], [6, 7, 8], [9, 10, 11], [12, 13, 14], [15, 16, 17]]
    assert kept.values.dtype == np.float32 and kept.radii is None


def test_compact_refuses_shapes_that_do_not_match() -> None:
    points = np.zeros((4, 3, 3))
    with pytest.raises(ValueError, match="present"):
        compact(points, np.ones((4, 2), bool))
    with pytest.raises(ValueError, match="radii"):
        compact(points, None, np.ones((3, 3)))
    with pytest.raises(ValueError, match="points"):
        compact(np.zeros((4, 3)))


def test_errors_against_numpy_and_by_hand() -> None:
    rng = np.random.default_rng(4)
    estimate, truth = rng.standard_normal((2, 200, 25, 3))
    truth[3, 4] = np.nan  # a joint without truth: NaN error, left out of the mean
    truth[9] = np.nan  # a frame without truth: NaN mean, quietly
    evaluation = np.arange(2, 23)
    with np.errstate(all="raise"):
        error_cm, mean = errors(estimate, truth, evaluation)
    assert np.array_equal(error_cm, 100 * np.linalg.norm(estimate - truth, axis=-1), equal_nan=True)
    with pytest.warns(RuntimeWarning):  # numpy's: the frame without truth
        expected = np.nanmean(error_cm[:, evaluation], axis=1)
    assert mean.shape == (200, 1)
    np.testing.assert_allclose(mean[:, 0], expected, rtol=1e-14)  # pairwise vs in-order sum
    assert np.isnan(mean[9, 0]) and not np.isnan(mean[3, 0])
    # by hand: errors 3-4-5 (5 cm), 6-8-10 (10 cm) and a NaN joint; the mean is 7.5 cm
    estimate = np.array([[[0.03, 0.04, 0.0], [0.06, 0.0, 0.08], [0.0, 0.0, 0.0]]])
    truth = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]])
    error_cm, mean = errors(estimate, truth, np.array([0, 1, 2]))
    np.testing.assert_allclose(error_cm[0, :2], [5.0, 10.0], rtol=1e-15)
    assert np.isnan(error_cm[0, 2]) and mean[0, 0] == pytest.approx(7.5, rel=1e-15)
    with pytest.raises(ValueError, match="evaluation joint"):
        errors(estimate, truth, np.array([3]))
    with pytest.raises(ValueError, match="differ"):
        errors(estimate, truth[:, :2], np.array([0]))


def test_time_indexes_keep_every_nanosecond() -> None:
    """A 30 Hz clock's durations reach Rerun exact (in float seconds, 7 % came back 1 ns
    short); Unix clocks become timestamps, exact too; frames are the sequence given."""
    t_ns = np.arange(1024, dtype=np.int64) * 33_333_333 + 10**12
    frames, time = time_indexes(np.arange(1024), t_ns, 5)
    assert frames.times.to_numpy().tolist() == list(range(1024))
    assert np.array_equal(time.times.to_numpy().astype(np.int64), t_ns - 5)
    unix = t_ns + 1_700_000_000 * 10**9
    (stamps,) = time_indexes(None, unix, int(unix[0]))
    assert stamps.times.type == pa.timestamp("ns")
    assert np.array_equal(stamps.times.to_numpy().astype(np.int64), unix)
