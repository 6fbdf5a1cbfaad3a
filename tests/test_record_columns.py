"""The recorder's Rerun columns, built as Arrow arrays on the numpy values, equal what Rerun's
own archetype path makes of the same data (Arrow type and every value), and its array helpers
equal the numpy definitions they replace, bit for bit."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from kinlog.record.layout import scalar_columns, skeleton_columns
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
