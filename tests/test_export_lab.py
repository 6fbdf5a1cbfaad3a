"""Exports in the lab frame: TRC y up and C3D z up on the floor (subject upright, frame named
and read back), MCAP with Foxglove FrameTransforms, and the ROS 2 bag read back by rosbags
and by kinlog's own ROS 2 reader to the fused skeleton."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from converters.arrow_file import ArrowReader
from converters.c3d import C3dReader
from converters.registry import open_reader
from converters.schema import positions_array, tracking_array
from converters.skeletons import AZURE_KINECT, KINECT_V2, joint_map
from kinlog.cli import app
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.samples import wave_motion, write_azure_csv, write_kinect_csv
from kinlog.simulate.writer import simulate_session

runner = CliRunner()
HEAD, FEET = KINECT_V2.index("Head"), [KINECT_V2.index(j) for j in ("FootLeft", "FootRight")]


def invoke(*args: str) -> dict:
    """Run the CLI with --json; the parsed output."""
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def read_trc(path: Path) -> tuple[list[str], list[str], np.ndarray]:
    """A TRC file as OpenSim's adapter reads it: the first line's cells, the marker names and
    the (frames, markers, 3) values in the file's units (NaN for empty cells)."""
    lines = path.read_text().split("\n")
    cells = [line.rstrip("\n").split("\t") for line in lines]
    names = [c for c in cells[3][2:] if c]
    rows = [r[:-1] if r[-1] == "" else r for r in cells[6:] if r != [""]]
    values = np.array([[float(c) if c else np.nan for c in r[2:]] for r in rows])
    return cells[0], names, values.reshape(len(rows), len(names), 3)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A simulated five-Kinect session (calibrated, Kinect v2), exported in the lab frame to
    TRC, C3D, MCAP and a ROS 2 bag, and fused to Arrow for the reference values."""
    tmp = tmp_path_factory.mktemp("lab")
    session = tmp / "sim"
    simulate_session(session, builtin_motion("walk_circle", 2.0))
    out = {name: tmp / name for name in ("out.trc", "out.c3d", "out.mcap", "bag", "fused.arrow")}
    options = {"--trc": "out.trc", "--c3d": "out.c3d", "--mcap": "out.mcap", "--ros2": "bag"}
    doc = invoke("export", str(session), *[a for o, n in options.items() for a in (o, str(out[n]))])
    result = runner.invoke(app, ["fuse", str(session), "-o", str(out["fused.arrow"]),
                                 "--no-diagnostics"])  # fmt: skip
    assert result.exit_code == 0, result.output
    with ArrowReader(out["fused.arrow"]) as reader:
        fused = reader.read_all()
    floor = open_session(session).floor()
    assert floor is not None
    return {"session": session, "doc": doc, "fused": fused, "floor": floor, **out}


def in_lab(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """``points`` (..., 3) moved by the 4x4 ``transform``."""
    return points @ transform[:3, :3].T + transform[:3, 3]


F32 = 1e-6
"""Tolerance against the fused Arrow file, m: it stores float32 (0.24 um steps at 2-4 m);
the exports are computed from the float64 fusion results."""


def test_trc_lab_frame_is_the_floor_frame_y_up(simulated: dict) -> None:
    first, _, mm = read_trc(simulated["out.trc"])
    assert first[4] == (
        "kinlog frame lab_y_up: lab frame: y up, origin on the floor estimated from the skeletons"
    )
    assert simulated["doc"]["trc"]["coordinates"] == "lab_y_up"
    fused = positions_array(simulated["fused"]).astype(float)
    want = in_lab(fused, simulated["floor"].to_lab(z_up=False))
    np.testing.assert_allclose(mm[:, :25] / 1000, want, atol=F32)
    # independent of the transform: heights along y are heights above the floor plane
    np.testing.assert_allclose(mm[:, :25, 1] / 1000, simulated["floor"].height_of(fused), atol=F32)
    assert (mm[:, HEAD, 1] > mm[:, FEET, 1].max(axis=1) + 1000).all()  # head > 1 m above feet
    assert np.nanpercentile(mm[:, FEET, 1], 2) == pytest.approx(0, abs=30)  # soles on the floor


def test_trc_halpe26_marker_names(simulated: dict, tmp_path: Path) -> None:
    """``--markers halpe26``: the fused joints Pose2Sim's HALPE_26 model knows under its
    names (17 of them), the same values; the rest and the per-Kinect points unchanged."""
    invoke("export", str(simulated["session"]), "--trc", str(tmp_path / "h.trc"),
           "--markers", "halpe26")  # fmt: skip
    _, names, mm = read_trc(tmp_path / "h.trc")
    _, kinect_names, kinect_mm = read_trc(simulated["out.trc"])
    pairs = {"Hip": "SpineBase", "RKnee": "KneeRight", "LBigToe": "FootLeft",
             "Neck": "SpineShoulder", "LWrist": "WristLeft", "Head": "Head"}  # fmt: skip
    for halpe, kinect in pairs.items():
        np.testing.assert_array_equal(mm[:, names.index(halpe)],
                                      kinect_mm[:, kinect_names.index(kinect)])  # fmt: skip
    renamed = [n for n, k in zip(names, kinect_names, strict=True) if n != k]
    assert len(renamed) == 17 and "HandTipLeft" in names  # 16 + KinectNeck; Head keeps its name
    assert len(set(names)) == len(names)
    np.testing.assert_array_equal(mm[:, names.index("KinectNeck")],
                                  kinect_mm[:, kinect_names.index("Neck")])  # fmt: skip
    assert names[25:] == kinect_names[25:]
    assert (
        "--markers must be one of"
        in runner.invoke(
            app, ["export", str(simulated["session"]), "--trc", "x.trc", "--markers", "coco"]
        ).stderr
    )


def test_c3d_lab_frame_z_up_and_labelled_on_read_back(simulated: dict) -> None:
    with C3dReader(simulated["out.c3d"]) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    assert reader.meta.coordinates == "lab_z_up"
    got = positions_array(table)[:, :25].astype(float)
    fused = positions_array(simulated["fused"]).astype(float)
    # C3D float32 mm on top of the Arrow's float32: two roundings
    np.testing.assert_allclose(got, in_lab(fused, simulated["floor"].to_lab(z_up=True)),
                               atol=2 * F32)  # fmt: skip
    np.testing.assert_allclose(got[..., 2], simulated["floor"].height_of(fused), atol=2 * F32)
    assert (got[:, HEAD, 2] > got[:, FEET, 2].max(axis=1) + 1.0).all()
    import ezc3d

    raw = ezc3d.c3d(str(simulated["out.c3d"]))
    assert raw["parameters"]["KINLOG"]["FRAME"]["value"] == ["lab_z_up"]


def test_mcap_frame_transforms_and_lab_scene(simulated: dict) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    session = open_session(simulated["session"])
    lab = simulated["floor"].to_lab(z_up=True)
    validators = {}
    with open(simulated["out.mcap"], "rb") as fh:
        reader = make_reader(fh)
        transforms, fused_scenes = [], []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            doc = json.loads(message.data)
            if schema.id not in validators:  # checked once, then every message against it
                document = json.loads(schema.data)
                validators[schema.id] = jsonschema.validators.validator_for(document)(document)
            if schema.name == "foxglove.FrameTransform" or message.sequence % 10 == 0:
                validators[schema.id].validate(doc)
            if schema.name == "foxglove.FrameTransform":
                assert channel.topic == "/kinlog/tf"
                transforms.append(doc)
            elif channel.topic == "/kinlog/fused/scene":
                fused_scenes.append(doc)
    names = [s.name for s in session.manifest.sources]
    assert [t["child_frame_id"] for t in transforms] == ["kinlog_global", *names]
    assert {t["parent_frame_id"] for t in transforms} == {"kinlog_world"}
    for t in transforms:  # each sensor's pose in the world: lab <- global <- sensor
        child = t["child_frame_id"]
        want = lab if child == "kinlog_global" else lab @ session.manifest.source(child).to_global
        q = t["rotation"]
        x, y, z, w = q["x"], q["y"], q["z"], q["w"]
        rotation = np.array([  # the quaternion's matrix, written out
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        np.testing.assert_allclose(rotation, want[:3, :3], atol=1e-12)
        translation = [t["translation"][a] for a in "xyz"]
        np.testing.assert_allclose(translation, want[:3, 3], atol=1e-12)
    fused = positions_array(simulated["fused"]).astype(float)
    tracking = tracking_array(simulated["fused"])
    first = fused_scenes[0]["entities"][0]
    assert first["frame_id"] == "kinlog_world"
    shown = np.flatnonzero(tracking[0] > 0)
    spheres = np.array([[s["pose"]["position"][a] for a in "xyz"] for s in first["spheres"]])
    np.testing.assert_allclose(spheres, in_lab(fused[0, shown], lab), atol=F32)


def test_ros2_bag_reads_back_to_the_fused_skeleton(simulated: dict) -> None:
    bag, frames = simulated["bag"], simulated["fused"].num_rows
    assert (bag / "metadata.yaml").is_file() and (bag / "bag.db3").is_file()
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
        assert counts == {"/tf_static": 1, "/kinlog/fused/markers": frames}
        assert types["/tf_static"] == "tf2_msgs/msg/TFMessage"
        assert types["/kinlog/fused/markers"] == "visualization_msgs/msg/MarkerArray"
        arrays = [reader.deserialize(raw, c.msgtype)
                  for c, _, raw in reader.messages() if c.topic != "/tf_static"]  # fmt: skip
    fused = positions_array(simulated["fused"]).astype(float)
    lab = in_lab(fused, simulated["floor"].to_lab(z_up=True))
    azure = [AZURE_KINECT.index(j) for j in ("HEAD", "PELVIS")]
    ids = [m.id for m in arrays[0].markers]
    assert {i // 100 for i in ids} == {0} and azure[0] in ids and azure[1] in ids
    head = next(m for m in arrays[0].markers if m.id == azure[0]).pose.position
    np.testing.assert_allclose((head.x, head.y, head.z), lab[0, HEAD], atol=F32)
    with open_reader(bag) as reader:  # kinlog's ROS 2 reader: the MarkerArray convention
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    assert reader.meta.skeleton.name == "azure_kinect" and reader.meta.coordinates == "ros_z_up"
    assert table.num_rows == frames
    got = positions_array(table)[:, joint_map(AZURE_KINECT, KINECT_V2)].astype(float)
    assert np.array_equal(np.isnan(got), np.isnan(lab))
    np.testing.assert_allclose(got[~np.isnan(got)], lab[~np.isnan(lab)], atol=F32)
    unmapped = sorted(set(range(32)) - set(joint_map(AZURE_KINECT, KINECT_V2).tolist()))
    assert (tracking_array(table)[:, unmapped] == 0).all()  # the k4abt-only joints: absent
    stamps = table.column("timestamp_ns").to_numpy()
    grid = simulated["fused"].column("timestamp_ns").to_numpy()
    np.testing.assert_array_equal(stamps[grid > 0], grid[grid > 0])


def test_ros2_refuses_an_existing_folder(simulated: dict) -> None:
    result = runner.invoke(app, ["export", str(simulated["session"]), "--ros2",
                                 str(simulated["bag"])])  # fmt: skip
    assert result.exit_code == 1 and "exists" in result.stderr


@pytest.mark.parametrize(
    ("folder", "file", "camera_up", "joints"),
    [("kinect-v2-csv", "Ges01_wavehand.csv", 1.0,  # Kinect v2: camera y already up
      ("Head", "FootLeft", "FootRight")),
     ("azure-dual", "set01_master_positions_3d.csv", -1.0,  # Azure: camera y down
      ("HEAD", "FOOT_LEFT", "FOOT_RIGHT"))],
)  # fmt: skip
def test_trc_lab_frame_upright_on_real_rigs(
    shared_data: Path,
    tmp_path: Path,
    folder: str,
    file: str,
    camera_up: float,
    joints: tuple[str, str, str],
) -> None:
    """Real Kinect v2 and Azure Kinect captures: in the lab frame the head is above the feet
    along +y in every frame showing them, more than 1 m in the median frame (an Azure's camera
    frame has it the other way)."""
    create_session(tmp_path / "s", [("k", shared_data / folder / file)])
    for frame in ("lab", "camera"):
        doc = invoke("export", str(tmp_path / "s"), "--trc", str(tmp_path / f"{frame}.trc"),
                     "--frame", frame)  # fmt: skip
        _, names, mm = read_trc(tmp_path / f"{frame}.trc")
        head = mm[:, names.index(joints[0]), 1]
        feet = np.nanmax(mm[:, [names.index(joints[1]), names.index(joints[2])], 1], axis=1)
        seen = np.isfinite(head) & np.isfinite(feet)
        assert seen.sum() > 100
        up = 1.0 if frame == "lab" else camera_up
        above = up * (head[seen] - feet[seen])  # mm; the Azure take has squats in it
        assert (above > 300).all() and np.median(above) > 1000, frame
    assert doc["trc"]["coordinates"] == ("kinect_v2_camera" if camera_up > 0 else
                                         "azure_depth_camera")  # fmt: skip


def test_no_floor_falls_back_to_the_camera_turned_up(shared_data: Path, tmp_path: Path) -> None:
    """KinectReader_joints.csv never shows both feet tracked: no floor, so the lab export is
    the camera frame turned y up, and the report and the file say so."""
    create_session(
        tmp_path / "s", [("k", shared_data / "kinect-v2-csv" / "KinectReader_joints.csv")]
    )
    doc = invoke("export", str(tmp_path / "s"), "--trc", str(tmp_path / "o.trc"))["trc"]
    assert doc["coordinates"] == "camera_y_up" and doc["on_floor"] is False
    first, _, _ = read_trc(tmp_path / "o.trc")
    assert first[4].startswith("kinlog frame camera_y_up: no floor found")
    # Kinect v2 camera (x left, y up, z forward) turned y up is itself
    np.testing.assert_allclose(np.array(doc["to_frame"]), np.eye(4), atol=1e-15)


def test_ros2_bag_in_mcap_storage(simulated: dict, tmp_path: Path) -> None:
    """``--ros2-storage mcap``: the same bag in MCAP storage (profile ros2), read back by
    kinlog's reader to the same table as the sqlite3 one."""
    doc = invoke("export", str(simulated["session"]), "--ros2", str(tmp_path / "bag"),
                 "--ros2-storage", "mcap")["ros2"]  # fmt: skip
    assert doc["storage"] == "mcap" and (tmp_path / "bag" / "bag.mcap").is_file()
    tables = []
    for bag in (tmp_path / "bag", simulated["bag"]):
        with open_reader(bag) as reader:
            tables.append(pa.Table.from_batches(list(reader.batches()), schema=reader.schema))
    assert tables[0]["timestamp_ns"].equals(tables[1]["timestamp_ns"])
    assert tables[0]["tracking_state"].equals(tables[1]["tracking_state"])
    np.testing.assert_array_equal(positions_array(tables[0]), positions_array(tables[1]))


def test_uncalibrated_session_stands_on_the_reference_floor(tmp_path: Path) -> None:
    """Two sensors with no calibration (a Kinect v2, y up, and an Azure, y down, both identity
    in the manifest): their frames disagree, so the lab floor comes from the reference alone
    and its up is the Kinect v2 camera's +y."""
    motion = wave_motion(40)
    write_kinect_csv(tmp_path / "a.csv", motion, start_ticks=22_002_000)  # clocks aligned
    write_azure_csv(tmp_path / "b.csv", motion)
    create_session(tmp_path / "s", [("a", tmp_path / "a.csv"), ("b", tmp_path / "b.csv")])
    doc = invoke("export", str(tmp_path / "s"), "--trc", str(tmp_path / "o.trc"))["trc"]
    assert doc["on_floor"] and doc["frame_note"].endswith("reference Kinect (not calibrated)")
    to_lab = np.array(doc["to_frame"])
    assert to_lab[1, :3] @ [0.0, 1.0, 0.0] > 0.99  # lab y = the reference camera's up
    session = open_session(tmp_path / "s")
    view = session.sensors()[session.reference_index]
    points, states = view.gather(np.arange(view.table.num_rows))
    feet = [KINECT_V2.index(j) for j in ("FootLeft", "FootRight", "AnkleLeft", "AnkleRight")]
    heights = in_lab(points[:, feet], to_lab)[..., 1][states[:, feet] == 2]
    assert np.percentile(heights, 2) == pytest.approx(0, abs=1e-9)  # the floor's percentile


def test_ros2_tf_static_equals_the_mcap_transforms(simulated: dict) -> None:
    """The bag's /tf_static and the MCAP's FrameTransforms put every frame in the same place."""
    with open(simulated["out.mcap"], "rb") as fh:
        mcap = {doc["child_frame_id"]: doc for doc in (
            json.loads(m.data) for _, c, m in make_reader(fh).iter_messages()
            if c.topic == "/kinlog/tf")}  # fmt: skip
    with AnyReader([simulated["bag"]]) as reader:
        (tf,) = [reader.deserialize(raw, c.msgtype)
                 for c, _, raw in reader.messages() if c.topic == "/tf_static"]  # fmt: skip
    assert [t.child_frame_id for t in tf.transforms] == list(mcap)
    for t in tf.transforms:
        assert t.header.frame_id == "kinlog_world"
        want = mcap[t.child_frame_id]
        got = t.transform
        assert (got.translation.x, got.translation.y, got.translation.z) == tuple(
            want["translation"][a] for a in "xyz")  # fmt: skip
        assert (got.rotation.x, got.rotation.y, got.rotation.z, got.rotation.w) == tuple(
            want["rotation"][a] for a in "xyzw")  # fmt: skip


def test_ros2_of_a_real_azure_session(shared_data: Path, tmp_path: Path) -> None:
    """An Azure-only session fuses in k4abt: the markers' joint index is the joint's own,
    and kinlog's reader gives back all 32 joints of the fused skeleton, in the lab frame."""
    csv = shared_data / "azure-dual" / "set01_master_positions_3d.csv"
    create_session(tmp_path / "s", [("master", csv)])
    invoke("export", str(tmp_path / "s"), "--ros2", str(tmp_path / "bag"))
    result = runner.invoke(app, ["fuse", str(tmp_path / "s"), "-o", str(tmp_path / "f.arrow"),
                                 "--no-diagnostics"])  # fmt: skip
    assert result.exit_code == 0, result.output
    with ArrowReader(tmp_path / "f.arrow") as reader:
        fused = positions_array(reader.read_all()).astype(float)
    floor = open_session(tmp_path / "s").floor()
    assert floor is not None
    with open_reader(tmp_path / "bag") as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    assert reader.meta.skeleton.name == "azure_kinect" and table.num_rows == len(fused) == 862
    want = in_lab(fused, floor.to_lab(z_up=True))
    got = positions_array(table).astype(float)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], atol=F32)
    head, feet = AZURE_KINECT.index("HEAD"), AZURE_KINECT.index("FOOT_LEFT")
    assert np.median(got[:, head, 2] - got[:, feet, 2]) > 1.0  # z up, upright
