"""Mocap and other capture formats: Motive CSV, C3D, Azure JSON, on real and hand-made files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from converters.azure_json import AzureJsonReader
from converters.c3d import C3dReader
from converters.errors import ConversionError
from converters.motive_csv import MotiveCsvReader
from converters.registry import detect
from converters.schema import orientations_array, positions_array, tracking_array
from converters.skeletons import AZURE_KINECT


def read(reader_type, path: Path, **kw) -> tuple[pa.Table, object]:
    with reader_type(path, **kw) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    return table, reader


def test_real_motive_markers(shared_data: Path) -> None:
    path = shared_data / "optitrack" / "test_markers_enabled.csv"
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    meta = dict(zip(header[::2], header[1::2], strict=False))
    names = lines[3].split(",")[2::3]
    data = [ln.split(",") for ln in lines[7:] if ln.strip()]
    table, reader = read(MotiveCsvReader, path, batch_rows=500)
    assert detect(path).name == "motive_csv"
    assert table.num_rows == len(data) == int(meta["Total Exported Frames"])
    assert list(reader.meta.skeleton.joints) == names and len(names) == 18
    assert reader.meta.rate_hz == float(meta["Export Frame Rate"]) == 360.0
    pos, state = positions_array(table), tracking_array(table)
    for row in (0, 700, len(data) - 1):
        cells = data[row]
        assert table["frame"][row].as_py() == int(cells[0])
        # Times from frame / rate (the exported seconds are rounded to the millisecond).
        assert table["device_timestamp_ns"][row].as_py() == round(int(cells[0]) * 1e9 / 360)
        for k in range(18):
            xyz = cells[2 + 3 * k : 5 + 3 * k]
            if all(xyz):
                np.testing.assert_allclose(pos[row, k], [float(v) / 1000 for v in xyz],
                                           rtol=1e-6)  # fmt: skip
                assert state[row, k] == 2
            else:
                assert state[row, k] == 0 and np.isnan(pos[row, k]).all()
    empty = sum(1 for cells in data for k in range(18) if not cells[2 + 3 * k])
    assert (state == 0).sum() == empty > 0


def test_real_c3d(shared_data: Path) -> None:
    import ezc3d

    path = shared_data / "c3d" / "Vicon.c3d"
    table, reader = read(C3dReader, path, batch_rows=100)
    c3d = ezc3d.c3d(str(path))  # the library's own numbers, in mm
    labels = c3d["parameters"]["POINT"]["LABELS"]["value"]
    points = c3d["data"]["points"]
    assert list(reader.meta.skeleton.joints) == labels and len(labels) == 51
    assert table.num_rows == points.shape[2] == 580 and reader.meta.rate_hz == 100.0
    pos, state = positions_array(table), tracking_array(table)
    np.testing.assert_allclose(pos[0, 0], [0.04416279, -0.27686194, 0.67569685], rtol=1e-6)
    np.testing.assert_allclose(pos[300, 10], points[:3, 10, 300] / 1000, rtol=1e-6)
    assert (state == 0).sum() == int(np.isnan(points[0]).sum()) == 305
    assert any("38 analog channels" in note for note in reader.report.notes)
    bad = path.parent / "missing.c3d"
    with pytest.raises(ConversionError, match="not a readable C3D"), C3dReader(bad):
        pass


def _azure_json(path: Path, names: list[str], n_frames: int = 6) -> dict:
    """An offline_processor JSON as the SDK sample writes it (keys sorted, indented)."""
    rng = np.random.default_rng(0)
    frames = []
    for k in range(n_frames):
        bodies = [] if k == 2 else [{"body_id": b, "joint_positions":
                                     rng.normal(0, 500, (32, 3)).round(3).tolist(),
                                     "joint_orientations": [[1.0, 0.0, 0.0, 0.0]] * 32}
                                    for b in (1, 2)]  # fmt: skip
        frames.append({"bodies": bodies, "frame_id": k, "num_bodies": len(bodies),
                       "timestamp_usec": 33_366 * k})  # fmt: skip
    doc = {"bone_list": [["SPINE_CHEST", "SPINE_NAVAL"]], "frames": frames,
           "joint_names": names, "k4abt_sdk_version": "1.1.2", "source_file": "a.mkv"}  # fmt: skip
    path.write_text(json.dumps(doc, indent=4, sort_keys=True))
    return doc


def test_azure_json_stream(tmp_path: Path) -> None:
    names = [n.replace("SPINE_NAVEL", "SPINE_NAVAL") for n in AZURE_KINECT.joints]
    names[0], names[3] = names[3], names[0]  # the file's own joint order is honoured
    path = tmp_path / "body.json"
    doc = _azure_json(path, names)
    assert detect(path).name == "azure_kinect_json"
    table, reader = read(AzureJsonReader, path, batch_rows=3)
    assert table.num_rows == 10 and reader.report.dropped == {"frame with no body": 1}
    body = doc["frames"][1]["bodies"][1]
    row = 3  # frame 1, body 2
    assert table["body_id"][row].as_py() == 2 and table["frame"][row].as_py() == 1
    pelvis = np.array(body["joint_positions"][3]) / 1000  # PELVIS is the file's 4th joint
    np.testing.assert_allclose(positions_array(table)[row, 0], pelvis, rtol=1e-6)
    assert table["device_timestamp_ns"][row].as_py() == 33_366_000
    assert (tracking_array(table) == 2).all()
    np.testing.assert_array_equal(orientations_array(table)[row, 5], [1, 0, 0, 0])


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda t: t[: len(t) // 2], 'no "joint_names" near the end'),
        (lambda t: t.replace('"frame_id": 3', '"frame_id": "x"'), "record 3"),
        (lambda t: t.replace('"frames": [', '"frames": {'), '"frames" is not an array'),
    ],
)
def test_azure_json_errors(tmp_path: Path, edit, words: str) -> None:
    path = tmp_path / "body.json"
    _azure_json(path, list(AZURE_KINECT.joints))
    path.write_text(edit(path.read_text()))
    with pytest.raises(ConversionError, match=words):
        read(AzureJsonReader, path)


def test_azure_json_truncated_frames(tmp_path: Path) -> None:
    """Cut in the middle of the frames array but with the tail kept: a truncated record."""
    path = tmp_path / "body.json"
    _azure_json(path, list(AZURE_KINECT.joints), n_frames=40)
    text = path.read_text()
    cut = text.index('"frame_id": 20')
    path.write_text(text[:cut] + text[text.index('"joint_names"') - 4 :])
    with pytest.raises(ConversionError, match="record 20"):
        read(AzureJsonReader, path)


def test_generated_c3d_round_trip(tmp_path: Path) -> None:
    from kinlog.simulate.samples import write_c3d

    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 1, (30, 3)), rng.normal(0, 1, (30, 3))
    b[10:12] = np.nan
    path = tmp_path / "gen.c3d"
    write_c3d(path, {"Subj:LKNE": a, "Subj:LANK": b}, rate_hz=200.0)
    table, reader = read(C3dReader, path, batch_rows=8)
    assert list(reader.meta.skeleton.joints) == ["Subj:LKNE", "Subj:LANK"]
    assert reader.meta.rate_hz == 200.0
    np.testing.assert_allclose(positions_array(table)[:, 0], a, atol=1e-6)
    state = tracking_array(table)
    assert (state[10:12, 1] == 0).all() and (state[:10, 1] == 2).all()
    assert np.isnan(positions_array(table)[10, 1]).all()
