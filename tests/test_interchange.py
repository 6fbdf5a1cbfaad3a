"""Exports for other tools: kinlog -> MCAP -> kinlog and kinlog -> C3D -> kinlog round trips,
TRC read back the way OpenSim's TRCFileAdapter reads it, MCAP checked with the mcap library."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from converters.arrow_file import ArrowReader
from converters.c3d import C3dReader
from converters.errors import ConversionError
from converters.kinlog_mcap import KinlogMcapReader
from converters.registry import detect, open_reader
from converters.schema import positions_array, tracking_array
from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import wave_motion, write_azure_csv, write_kinect_csv

runner = CliRunner()
N_FRAMES = 45


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A two-Kinect session (a KinectReader CSV and an Azure CSV with orientations absent, two
    bodies), exported to MCAP, TRC and C3D, and fused to Arrow for the reference values."""
    tmp = tmp_path_factory.mktemp("interchange")
    motion = wave_motion(N_FRAMES, n_bodies=2)
    motion.tracking_state[:5, :, KINECT_V2.index("ThumbRight")] = 0  # fused: NaN until seen
    write_kinect_csv(tmp / "a.csv", motion, start_ticks=22_002_000)
    write_azure_csv(tmp / "b.csv", motion)
    session = tmp / "session"
    create_session(session, [("a", tmp / "a.csv"), ("b", tmp / "b.csv")])
    out = {
        "session": session,
        "mcap": tmp / "out.mcap",
        "trc": tmp / "out.trc",
        "c3d": tmp / "out.c3d",
        "fused": tmp / "fused.arrow",
    }
    result = runner.invoke(
        app,
        [
            "export",
            str(session),
            "--mcap",
            str(out["mcap"]),
            "--trc",
            str(out["trc"]),
            "--c3d",
            str(out["c3d"]),
            "--frame",
            "camera",  # the two sensors are not calibrated: no common floor to stand on
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    out["doc"] = json.loads(result.stdout)  # type: ignore[assignment]
    result = runner.invoke(app, ["fuse", str(session), "-o", str(out["fused"]), "--no-diagnostics"])
    assert result.exit_code == 0, result.output
    return out


def assert_same_table(got: pa.Table, want: pa.Table) -> None:
    """Equal schema (metadata included) and equal values; in the joint lists NaN equals NaN
    (numpy's comparison), which ``Table.equals`` does not grant."""
    assert got.schema.equals(want.schema, check_metadata=True)
    for name in want.schema.names:
        got_values, want_values = got[name].to_pylist(), want[name].to_pylist()
        if pa.types.is_fixed_size_list(want.schema.field(name).type):
            np.testing.assert_array_equal(
                np.array(got_values, dtype=float), np.array(want_values, dtype=float), err_msg=name
            )
        else:
            assert got_values == want_values, name


def test_mcap_round_trip_is_exact(exported: dict) -> None:
    session = open_session(exported["session"])
    path = exported["mcap"]
    assert detect(path).name == "kinlog_mcap"
    readers = {
        "a": open_reader(path, topic="a"),  # through the registry, by stream name
        "b": KinlogMcapReader(path, topic="/kinlog/b/skeleton", batch_rows=7),
    }
    for name, stream in readers.items():
        with stream as reader:
            table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        _, want = session.source(name)
        assert_same_table(table, want)
        assert reader.meta == session.source(name)[0]
    with ArrowReader(exported["fused"]) as reader:
        fused_want = reader.read_all()
    with KinlogMcapReader(path) as reader:  # default stream: the fused one
        fused = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    assert np.isnan(positions_array(fused_want)).any()  # never-observed joints: NaN kept
    assert_same_table(fused, fused_want)
    assert exported["doc"]["mcap"]["streams"] == ["a", "b", "fused"]


def test_mcap_channels_and_drawings(exported: dict) -> None:
    """What any MCAP reader sees: kinlog's profile, JSON channels with JSON Schemas, rows as
    JSON, and SceneUpdates with the skeleton z up in the global frame."""
    jsonschema = pytest.importorskip("jsonschema")
    session = open_session(exported["session"])
    with open(exported["mcap"], "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "kinlog"
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        for stream in ("a", "b", "fused"):
            for kind, schema in (
                ("skeleton", "kinlog.Skeleton"),
                ("scene", "foxglove.SceneUpdate"),
            ):
                channel = topics[f"/kinlog/{stream}/{kind}"]
                assert channel.message_encoding == "json"
                assert summary.schemas[channel.schema_id].name == schema
                assert summary.schemas[channel.schema_id].encoding == "jsonschema"
        counts = summary.statistics.channel_message_counts
        _, table_a = session.source("a")
        assert counts[topics["/kinlog/a/skeleton"].id] == table_a.num_rows
        messages = [
            (json.loads(schema.data), json.loads(m.data))
            for schema, _, m in reader.iter_messages(log_time_order=False)
        ]
    for schema, message in messages[::97]:  # every channel's messages meet its JSON Schema
        jsonschema.validate(message, schema)
    n_tf = counts[topics["/kinlog/tf"].id]
    assert n_tf == 3  # sources a and b, and the global frame
    (_, row), (_, scene) = messages[n_tf : n_tf + 2]  # source a's first row and its drawing
    assert row["joints"] == list(KINECT_V2.joints) and len(row["positions"]) == 25
    entity = scene["entities"][0]
    assert entity["id"] == f"a/{row['body_id']}" and entity["frame_id"] == "kinlog_world"
    shown = [j for j, s in enumerate(row["tracking_state"]) if s > 0]
    assert len(entity["spheres"]) == len(shown)
    x, y, z = row["positions"][shown[0]]  # source a is the reference: its frame is global
    sphere = entity["spheres"][0]["pose"]["position"]
    # Kinect v2 camera -> z up, drawn to the micrometre
    assert (sphere["x"], sphere["y"], sphere["z"]) == pytest.approx((z, x, y), abs=5e-7)


def test_c3d_round_trip(exported: dict) -> None:
    """kinlog -> C3D -> kinlog: positions within one float32 ulp (C3D stores float32 mm, so
    m -> mm -> m rounds twice), the missing joints missing, the grid rate kept."""
    import ezc3d

    session = open_session(exported["session"])
    with C3dReader(exported["c3d"]) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    joints = list(KINECT_V2.joints)
    labels = [*joints, *(f"{s}:{j}" for s in ("a", "b") for j in joints)]
    assert list(reader.meta.skeleton.joints) == labels and reader.meta.rate_hz == 30.0
    assert reader.meta.coordinates == "kinect_v2_camera"  # --frame camera, named in KINLOG:
    with ArrowReader(exported["fused"]) as fused_reader:
        fused = fused_reader.read_all()
    got, want = positions_array(table)[:, :25], positions_array(fused)
    assert np.array_equal(np.isnan(got), np.isnan(want)) and np.isnan(want).any()
    np.testing.assert_array_max_ulp(got[~np.isnan(got)], want[~np.isnan(want)], maxulp=1)
    assert ((tracking_array(table)[:, :25] == 0) == np.isnan(want).any(axis=2)).all()
    seen = np.stack(
        [np.where(g.valid[..., None], g.positions, np.nan) for g in session.frames()]
    ).reshape(len(got), -1, 3)
    np.testing.assert_allclose(positions_array(table)[:, 25:], seen, rtol=2e-7)
    raw = ezc3d.c3d(str(exported["c3d"]))  # missing points: residual -1, as C3D expects
    residual = raw["data"]["meta_points"]["residuals"][0]
    missing = np.isnan(want).any(axis=2)
    assert (missing == (residual[:25] < 0).T).all()
    assert raw["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]


def opensim_tokens(line: str) -> list[str]:
    """OpenSim's FileAdapter::tokenize on tabs: a cell per tab, a trailing cell if non-empty."""
    cells = line.rstrip("\r\n").split("\t")
    return cells[:-1] if cells[-1] == "" else cells


def test_trc_reads_like_opensim(exported: dict) -> None:
    lines = exported["trc"].read_text().split("\n")
    first = opensim_tokens(lines[0])
    assert first[:4] == ["PathFileType", "4", "(X/Y/Z)", "out.trc"]
    assert first[4].startswith("kinlog frame kinect_v2_camera: camera frame") and len(first) == 5
    keys, values = opensim_tokens(lines[1]), opensim_tokens(lines[2])
    meta = dict(zip(keys, values, strict=True))
    n_markers = 75
    assert meta == {
        "DataRate": "30",
        "CameraRate": "30",
        "NumFrames": str(N_FRAMES),
        "NumMarkers": str(n_markers),
        "Units": "mm",
        "OrigDataRate": "30",
        "OrigDataStartFrame": "1",
        "OrigNumFrames": str(N_FRAMES),
    }
    names = [c for c in opensim_tokens(lines[3]) if c]
    assert names[:3] == ["Frame#", "Time", "SpineBase"] and len(names) == n_markers + 2
    assert [c for c in opensim_tokens(lines[4]) if c][:4] == ["X1", "Y1", "Z1", "X2"]
    assert lines[5] == ""
    rows = [opensim_tokens(line) for line in lines[6:] if line]
    assert len(rows) == N_FRAMES and all(len(r) == 2 + 3 * n_markers for r in rows)
    assert [int(r[0]) for r in rows] == list(range(1, N_FRAMES + 1))
    np.testing.assert_allclose([float(r[1]) for r in rows], np.arange(N_FRAMES) / 30, atol=1e-9)
    cells = np.array([[float(c) if c else np.nan for c in r[2:]] for r in rows])
    with ArrowReader(exported["fused"]) as reader:
        fused = positions_array(reader.read_all())
    np.testing.assert_allclose(cells[:, : 3 * 25].reshape(-1, 25, 3) / 1000, fused, atol=1e-9)
    assert exported["doc"]["trc"]["coordinates"] == "kinect_v2_camera"


def test_damaged_mcap_is_one_line(exported: dict, tmp_path: Path) -> None:
    data = exported["mcap"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    result = runner.invoke(app, ["convert", str(cut), "-o", str(tmp_path / "x.arrow")])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"kinlog: error: {cut}: summary: "), lines
    with pytest.raises(ConversionError, match="no stream 'c'; streams: /kinlog/a/skeleton"):
        KinlogMcapReader(exported["mcap"], topic="c").__enter__()
