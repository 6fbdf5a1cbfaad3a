"""The compiled placement of source rows into the global frame (`kinlog.session.placing`)
and the gather built on it: checked by hand and against the numpy expression it replaced."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from converters.schema import positions_array, tracking_array
from kinlog.session.directory import SensorView
from kinlog.session.manifest import SourceSpec
from kinlog.session.placing import place


def quarter_turn_about_z(shift: tuple[float, float, float]) -> np.ndarray:
    """4x4: x -> y, y -> -x, then ``shift``."""
    transform = np.eye(4)
    transform[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    transform[:3, 3] = shift
    return transform


def test_place_rotates_shifts_picks_joints_and_writes_only_its_rows() -> None:
    points = np.array([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.5]]], dtype=np.float32)  # 1 row, 2 joints
    tracking = np.array([[2, 1]], dtype=np.uint8)
    out = np.full((3, 2, 3), -7.0)
    out_tracking = np.full((3, 2), 9, dtype=np.uint8)
    # output joint 0 is source joint 1 and output joint 1 is source joint 0; source row 0
    # goes to output row 2
    place(points, tracking, np.array([1, 0]), np.array([2]), quarter_turn_about_z((1, 2, 3)),
          out, out_tracking)  # fmt: skip
    # by hand: (0, 2, 0.5) -> (-2, 0, 0.5) + (1, 2, 3); (1, 0, 0) -> (0, 1, 0) + (1, 2, 3)
    assert out[2].tolist() == [[-1.0, 2.0, 3.5], [1.0, 3.0, 3.0]]
    assert out_tracking[2].tolist() == [1, 2]
    assert (out[:2] == -7.0).all() and (out_tracking[:2] == 9).all()  # untouched


def test_place_matches_the_numpy_transform_into_a_strided_slice() -> None:
    rng = np.random.default_rng(3)
    points = rng.normal(size=(50, 7, 3)).astype(np.float32)
    tracking = rng.integers(0, 3, size=(50, 7)).astype(np.uint8)
    joints = np.array([6, 0, 3, 3, 1])
    angle = 0.7
    transform = np.eye(4)
    transform[:3, :3] = [[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0],
                         [-math.sin(angle), 0.0, math.cos(angle)]]  # fmt: skip
    transform[:3, 3] = [0.3, -1.2, 4.0]
    block = np.full((60, 2, 5, 3), np.nan)  # the second sensor's slice is strided
    block_tracking = np.zeros((60, 2, 5), dtype=np.uint8)
    rows = rng.permutation(60)[:50]
    place(points, tracking, joints, rows, transform, block[:, 1], block_tracking[:, 1])
    expected = points[:, joints].astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
    np.testing.assert_allclose(block[rows, 1], expected, rtol=0, atol=1e-12)
    assert (block_tracking[rows, 1] == tracking[:, joints]).all()
    untouched = np.setdiff1d(np.arange(60), rows)
    assert np.isnan(block[untouched, 1]).all() and np.isnan(block[:, 0]).all()


def test_place_refuses_rows_that_do_not_match_the_points() -> None:
    points = np.zeros((3, 2, 3), dtype=np.float32)
    with pytest.raises(ValueError, match="2 target rows for 3 source rows"):
        place(points, np.zeros((3, 2), np.uint8), np.arange(2), np.arange(2), np.eye(4),
              np.empty((3, 2, 3)), np.empty((3, 2), np.uint8))  # fmt: skip


def test_gather_leaves_missing_rows_nan_and_untracked() -> None:
    batch = pa.RecordBatch.from_pydict(
        {
            "positions": pa.array(
                [[[float(r), float(j), 0.0] for j in range(3)] for r in range(4)],
                type=pa.list_(pa.list_(pa.float32(), 3), 3),
            ),
            "tracking_state": pa.array([[2, 1, 0]] * 4, type=pa.list_(pa.uint8(), 3)),
        }
    )
    table = pa.Table.from_batches([batch])
    spec = SourceSpec("k", "kinect", "k.arrow", "kinect_v2", quarter_turn_about_z((0, 0, 1)))
    view = SensorView(spec, table, np.array([2, 0]))
    positions, tracking = view.gather(np.array([3, -1, 0]))
    assert positions.shape == (3, 2, 3) and tracking.dtype == np.uint8
    # row 3: joint 2 is (3, 2, 0) -> (-2, 3, 1); joint 0 is (3, 0, 0) -> (0, 3, 1)
    assert positions[0].tolist() == [[-2.0, 3.0, 1.0], [0.0, 3.0, 1.0]]
    assert np.isnan(positions[1]).all() and (tracking[1] == 0).all()
    assert tracking[0].tolist() == [0, 2] and tracking[2].tolist() == [0, 2]
    local, _ = view.gather(np.array([3]), local=True)
    assert local[0].tolist() == [[3.0, 2.0, 0.0], [3.0, 0.0, 0.0]]
    assert (tracking_array(table)[[3, 0]][:, [2, 0]] == tracking[[0, 2]]).all()
    assert positions_array(table).shape == (4, 3, 3)


def test_place_refuses_indices_outside_its_arrays() -> None:
    """The compiled loop checks no index, so `place` checks them first."""
    points = np.zeros((2, 3, 3), dtype=np.float32)
    tracking = np.zeros((2, 3), np.uint8)
    out, out_tracking = np.empty((4, 2, 3)), np.empty((4, 2), np.uint8)
    with pytest.raises(ValueError, match="joint index outside the source's 3 joints"):
        place(points, tracking, np.array([0, 3]), np.arange(2), np.eye(4), out, out_tracking)
    with pytest.raises(ValueError, match="target row outside the 4 output rows"):
        place(points, tracking, np.array([0, 2]), np.array([1, 4]), np.eye(4), out, out_tracking)
    with pytest.raises(ValueError, match="outputs"):
        place(points, tracking, np.array([0, 2]), np.arange(2), np.eye(4), out[:, :1], out_tracking)
