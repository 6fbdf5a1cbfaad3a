"""Motive CSV edge cases on generated exports, and markers as joints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from converters.errors import ConversionError
from converters.motive_csv import MotiveCsvReader
from converters.schema import orientations_array, positions_array, tracking_array
from kinlog.errors import KinlogError
from kinlog.session.markers import MarkerMapping, apply_weights
from kinlog.simulate.samples import write_motive_csv


def read(path: Path) -> tuple[pa.Table, MotiveCsvReader]:
    with MotiveCsvReader(path, batch_rows=7) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    return table, reader


def test_rigid_bodies_bones_units_and_gaps(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    hip = rng.normal(0, 1, (20, 3))
    knee = rng.normal(0, 1, (20, 3))
    knee[5:9] = np.nan  # occluded
    quat = np.tile([0.0, 0.0, np.sin(0.25), np.cos(0.25)], (20, 1))  # x, y, z, w
    path = tmp_path / "bones.csv"
    write_motive_csv(path, {"Skel:Hip": hip, "Skel:LShin": knee, "Hip": hip + 1}, rate_hz=240,
                     units="Centimeters", kinds={"Skel:Hip": "Bone", "Skel:LShin": "Bone",
                                                 "Hip": "Rigid Body"},
                     rotations={"Skel:Hip": quat}, parents={"Skel:LShin": "Skel:Hip"})  # fmt: skip
    table, reader = read(path)
    model = reader.meta.skeleton
    assert list(model.joints) == ["Skel:Hip", "Skel:LShin", "Hip"]
    assert model.bones == ((0, 1),)
    np.testing.assert_allclose(positions_array(table)[:, 0], hip, atol=1e-6)  # cm -> m
    assert (tracking_array(table)[5:9, 1] == 0).all() and (tracking_array(table)[:5, 1] == 2).all()
    # Motive's x, y, z, w becomes w, x, y, z; entities without rotation are NaN.
    np.testing.assert_allclose(orientations_array(table)[3, 0], quat[3, [3, 0, 1, 2]], rtol=1e-6)
    assert np.isnan(orientations_array(table)[3, 1]).all()
    assert table["device_timestamp_ns"][10].as_py() == round(10 * 1e9 / 240)


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (
            lambda ls: [
                *ls[:2],
                ",Type,,,",
                ",Name,,,",
                *ls[4:6],
                ",,,,",
                "Frame,Time (Seconds),,",
                "0,0.0,,",
            ],
            "no position columns",
        ),
        (lambda ls: [*ls[:9], ls[9].replace("0.", "x.", 1), *ls[10:]], "line 10: field"),
        (lambda ls: [ls[0].replace("Millimeters", "Furlongs"), *ls[1:]], "Length Units"),
        (lambda ls: ls[:5], "before the 'Frame,Time' header"),
    ],
)
def test_bad_exports(tmp_path: Path, edit, words: str) -> None:
    path = tmp_path / "m.csv"
    write_motive_csv(path, {"a": np.ones((5, 3)), "b": np.zeros((5, 3))})
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    with pytest.raises(ConversionError, match=words):
        read(path)


def test_markers_as_joints_weighted_and_prefixed() -> None:
    mapping = MarkerMapping.parse(
        {"KneeLeft": {"LKNE": 1, "LKNEM": 3}, "AnkleLeft": "LANK"}, "test"
    )
    mocap = ["Subj:LKNE", "Subj:LKNEM", "Subj:LANK", "HipLeft"]
    weights = mapping.weights(["KneeLeft", "AnkleLeft", "HipLeft", "Head"], mocap)
    np.testing.assert_allclose(weights, [[0.25, 0.75, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
                                         [0, 0, 0, 0]])  # fmt: skip
    points = np.array([[[0, 0, 0], [4, 0, 0], [1, 1, 1], [2, 2, 2]],
                       [[0, 0, 0], [np.nan] * 3, [1, 1, 1], [2, 2, 2]]], dtype=float)  # fmt: skip
    joints = apply_weights(weights, points)
    np.testing.assert_allclose(joints[0, 0], [3, 0, 0])  # 0.25 * 0 + 0.75 * 4
    assert np.isnan(joints[1, 0]).all()  # a knee marker missing: no partial mean
    np.testing.assert_allclose(joints[1, 1], [1, 1, 1])
    assert np.isnan(joints[:, 3]).all()  # Head has no truth
    builtin = MarkerMapping.parse("motive_skeleton", "test")
    w = builtin.weights(["KneeLeft"], ["Skeleton 001:LShin", "Skeleton 001:Hip"])
    np.testing.assert_array_equal(w, [[1, 0]])
    with pytest.raises(KinlogError, match="mocap has no point 'LKNE'"):
        mapping.weights(["KneeLeft"], ["x"])
    with pytest.raises(KinlogError, match="unknown built-in joint_map 'vicon'"):
        MarkerMapping.parse("vicon", "test")
