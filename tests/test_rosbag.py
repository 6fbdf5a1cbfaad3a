"""ROS bags: the real ROS 1 and ROS 2 bags, generated tracker bags in every storage, errors.

Expected values come from rosbags decoding the real bag directly, or from the motion that
went into a generated bag and transforms written out here by hand.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from converters.errors import ConversionError
from converters.registry import detect, open_reader
from converters.rosbag import RosbagReader
from converters.schema import orientations_array, positions_array, tracking_array
from converters.skeletons import AZURE_KINECT, KINECT_V2, joint_map
from kinlog.cli import app
from kinlog.simulate.samples import OPENNI_FRAMES, wave_motion, write_ros_bag

runner = CliRunner()
START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 1e9 / 30
SPACING_NS = 40_000  # openni_tracker stamps each joint with its own ros::Time::now()
# openni_depth_frame in camera_link: 0.1 m forward, 0.2 m right, 1.3 m up, turned 90 deg left.
MOUNT_T = np.array([0.1, -0.2, 1.3])
MOUNT_Q = (0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4))  # x, y, z, w
MOUNT_R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
VARIANTS = [
    pytest.param({"ros": 1}, id="ros1-none"),
    pytest.param({"ros": 1, "compression": "bz2"}, id="ros1-bz2"),
    pytest.param({"ros": 1, "compression": "lz4"}, id="ros1-lz4"),
    pytest.param({"ros": 2, "storage": "sqlite3"}, id="ros2-sqlite3"),
    pytest.param({"ros": 2, "storage": "mcap"}, id="ros2-mcap"),
]


def read(path: Path, **options) -> tuple[pa.Table, RosbagReader]:
    with RosbagReader(path, **options) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    return table, reader


def bag_path(tmp_path: Path, variant: dict) -> Path:
    return tmp_path / ("gen.bag" if variant["ros"] == 1 else "gen_bag")


def test_real_ros1_tf_frames_as_joints(shared_data: Path, tmp_path: Path) -> None:
    """example.bag's turtles as two joints: every /tf sample of them, as rosbags decodes it."""
    path = shared_data / "ros1" / "example.bag"
    mapping = tmp_path / "turtles.toml"
    mapping.write_text('[joints]\nturtle1 = "turtle1"\nturtle2 = "turtle2"\n')
    table, reader = read(path, mapping=mapping)
    decoded = []
    with AnyReader([path]) as bag:
        tf = [c for c in bag.connections if c.topic == "/tf"]
        for connection, _, raw in bag.messages(connections=tf):
            for t in bag.deserialize(raw, connection.msgtype).transforms:
                stamp = t.header.stamp.sec * 1_000_000_000 + t.header.stamp.nanosec
                r, p = t.transform.rotation, t.transform.translation
                decoded.append((t.child_frame_id, stamp, p.x, p.y, p.z, r.w, r.x, r.y, r.z))
    assert {d[0] for d in decoded} == {"turtle1", "turtle2"}
    assert reader.meta.skeleton.joints == ("turtle1", "turtle2")
    assert reader.meta.source_format == "ros1_bag" and reader.meta.coordinates == "ros_z_up"
    assert "tf composed into 'world', the root of the tree" in reader.report.notes
    pos, rot, state = positions_array(table), orientations_array(table), tracking_array(table)
    times = table["timestamp_ns"].to_numpy()
    got = sorted(
        (name, *pos[i, j], *rot[i, j])
        for i in range(table.num_rows)
        for j, name in enumerate(reader.meta.skeleton.joints)
        if state[i, j] == 2
    )
    want = sorted((d[0], *np.float32(d[2:])) for d in decoded)
    assert len(got) == len(want) == 2688 and got == want
    assert set(times) <= {d[1] for d in decoded}
    np.testing.assert_array_equal(table["device_timestamp_ns"].to_numpy(), times)


def test_real_bags_list_their_topics(shared_data: Path) -> None:
    for path in (
        shared_data / "ros1" / "example.bag",
        shared_data / "ros2" / "talker_db3",
        shared_data / "ros2" / "talker_db3" / "talker.db3",
    ):
        result = runner.invoke(app, ["inspect", str(path), "--json"])
        assert result.exit_code == 0, result.output
        store = get_typestore(Stores.ROS2_HUMBLE)
        with AnyReader([path], default_typestore=store) as bag:
            want = {c.topic: [c.msgtype, 0] for c in bag.connections}
            for c in bag.connections:
                want[c.topic][1] += c.msgcount
        got = {t["name"]: [t["type"], t["count"]] for t in json.loads(result.stdout)["topics"]}
        assert got == want
    assert got["/topic"] == ["std_msgs/msg/String", 10]
    assert detect(shared_data / "ros2" / "talker_db3").name == "ros2_bag"
    with pytest.raises(ConversionError, match=r"no skeleton topic .*/topic \(std_msgs/msg/Str"):
        read(shared_data / "ros2" / "talker_db3")


@pytest.mark.parametrize("variant", VARIANTS)
def test_generated_openni_tf_skeletons(tmp_path: Path, variant: dict) -> None:
    motion = wave_motion(24, n_bodies=2)
    path = bag_path(tmp_path, variant)
    write_ros_bag(
        path,
        motion,
        "openni_tf",
        start_ns=START_NS,
        joint_spacing_ns=SPACING_NS,
        mount=(MOUNT_T, MOUNT_Q),
        **variant,
    )
    assert detect(path).name == ("ros1_bag" if variant["ros"] == 1 else "ros2_bag")
    table, reader = read(path)
    frames, bodies = np.nonzero(motion.present)
    assert table.num_rows == len(frames) == 2 * 24 - 4  # body 2 leaves for 4 frames
    assert table["body_id"].to_pylist() == (bodies + 1).tolist()
    assert table["frame"].to_pylist() == frames.tolist()  # both bodies of an instant: one frame
    first_joint = np.round(frames * PERIOD_NS).astype(np.int64) + bodies * 15 * SPACING_NS
    assert table["timestamp_ns"].to_pylist() == (START_NS + first_joint).tolist()
    assert "tf composed into 'camera_link', the root of the tree" in reader.report.notes
    pos, state = positions_array(table), tracking_array(table)
    # openni's left_* frames are the person's right side: left_hand_1 is HandRight.
    for nite, v2 in OPENNI_FRAMES.items():
        j = KINECT_V2.index(v2)
        in_ros = motion.positions[frames, bodies, j][:, [2, 0, 1]]  # x forward, y left, z up
        np.testing.assert_allclose(pos[:, j], in_ros @ MOUNT_R.T + MOUNT_T, atol=1e-6, err_msg=nite)
    tracked = [KINECT_V2.index(v2) for v2 in OPENNI_FRAMES.values()]
    assert (state[:, tracked] == 2).all() and (np.delete(state, tracked, axis=1) == 0).all()
    quaternion = orientations_array(table)[0, tracked[0]]
    np.testing.assert_allclose(quaternion, [MOUNT_Q[3], *MOUNT_Q[:3]], atol=1e-7)


def test_fixed_frame_and_mapping_toml(tmp_path: Path) -> None:
    motion = wave_motion(6)
    path = tmp_path / "openni.bag"
    write_ros_bag(path, motion, "openni_tf", mount=(MOUNT_T, MOUNT_Q))
    table, _ = read(path, fixed_frame="openni_depth_frame")
    head = KINECT_V2.index("Head")
    np.testing.assert_allclose(
        positions_array(table)[:, head], motion.positions[:, 0, head][:, [2, 0, 1]], atol=1e-6
    )
    mapping = tmp_path / "literal.toml"
    mapping.write_text(
        'skeleton = "kinect_v2"\nstamp_tolerance_ms = 1\n'
        '[joints]\nleft_hand = "HandLeft"\nhead = "Head"\n'
    )
    table, _ = read(path, mapping=mapping, fixed_frame="openni_depth_frame")
    state = tracking_array(table)
    assert (state[:, [head, KINECT_V2.index("HandLeft")]] == 2).all() and state.sum() == 2 * 2 * 6
    np.testing.assert_allclose(
        positions_array(table)[:, KINECT_V2.index("HandLeft")],
        motion.positions[:, 0, KINECT_V2.index("HandRight")][:, [2, 0, 1]],
        atol=1e-6,
    )


@pytest.mark.parametrize("variant", VARIANTS)
def test_generated_azure_marker_bodies(tmp_path: Path, variant: dict) -> None:
    motion = wave_motion(20, n_bodies=2)
    path = bag_path(tmp_path, variant)
    write_ros_bag(path, motion, "azure_markers", start_ns=START_NS, **variant)
    table, reader = read(path)
    assert reader.meta.skeleton is AZURE_KINECT
    assert reader.meta.coordinates == "azure_depth_camera"  # the driver's depth_camera_link
    frames, bodies = np.nonzero(motion.present)
    assert table["body_id"].to_pylist() == (bodies + 1).tolist()
    assert table["frame"].to_pylist() == frames.tolist()
    assert (
        table["timestamp_ns"].to_pylist()
        == (START_NS + np.round(frames * PERIOD_NS).astype(np.int64)).tolist()
    )
    assert (tracking_array(table) == 2).all()
    from_v2 = joint_map(AZURE_KINECT, KINECT_V2)  # the k4abt joint of each Kinect v2 joint
    want = motion.positions[frames, bodies] * [-1.0, -1.0, 1.0]  # x right, y down
    np.testing.assert_allclose(positions_array(table)[:, from_v2], want, atol=1e-6)


def _write_ros2(path: Path, messages: list[tuple[str, str, int, object]]) -> None:
    """A ROS 2 bag (sqlite3) of already built (topic, type, time, message) entries."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    connections: dict[str, object] = {}
    with Ros2Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        for topic, msgtype, t_ns, message in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], t_ns, store.serialize_cdr(message, msgtype))


def _ros2_types():
    t = get_typestore(Stores.ROS2_HUMBLE).types

    def header(t_ns: int, frame: str):
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
            frame_id=frame,
        )

    def transform(t_ns: int, parent: str, child: str, xyz, q=(0.0, 0.0, 0.0, 1.0)):
        return t["geometry_msgs/msg/TransformStamped"](
            header=header(t_ns, parent),
            child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
            ),
        )

    def pose(xyz):
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )

    return t, header, transform, pose


def test_kinect2_tracker_chain_of_joint_frames(tmp_path: Path) -> None:
    """kinect2_tracker publishes each joint relative to its parent joint, under a user_<n>
    prefix with leading slashes; a joint whose parent joint is missing is not tracked."""
    t, _, transform, _ = _ros2_types()
    prefix = "/kinect/user_3"
    torso, hip, knee = np.array([0.1, 0.2, 2.0]), np.array([-0.1, -0.1, 0.0]), [0.0, -0.4, 0.0]
    steps = []
    for k in range(3):
        t_ns = START_NS + k * 33_000_000
        chain = [
            transform(t_ns, "/kinect_camera_frame", f"{prefix}/torso", torso + 0.01 * k),
            transform(t_ns, f"{prefix}/torso", f"{prefix}/left_hip", hip),
            transform(t_ns, f"{prefix}/left_hip", f"{prefix}/left_knee", knee),
        ]
        if k == 2:
            del chain[1]
        steps.extend(
            ("/tf", "tf2_msgs/msg/TFMessage", t_ns, t["tf2_msgs/msg/TFMessage"](transforms=[tr]))
            for tr in chain
        )
    static = transform(START_NS, "kinect_link", "kinect_camera_frame", MOUNT_T, MOUNT_Q)
    path = tmp_path / "k2"
    _write_ros2(
        path,
        [
            (
                "/tf_static",
                "tf2_msgs/msg/TFMessage",
                START_NS,
                t["tf2_msgs/msg/TFMessage"](transforms=[static]),
            ),
            *steps,
        ],
    )
    table, reader = read(path)
    pos, state = positions_array(table), tracking_array(table)
    assert table["body_id"].to_pylist() == [3, 3, 3]
    knee_joint, hip_joint = KINECT_V2.index("KneeLeft"), KINECT_V2.index("HipLeft")
    for k in range(2):
        want = (torso + 0.01 * k + hip + knee) @ MOUNT_R.T + MOUNT_T
        np.testing.assert_allclose(pos[k, knee_joint], want, atol=1e-6)
    assert state[2, knee_joint] == 0 and state[2, hip_joint] == 0
    assert state[2, KINECT_V2.index("SpineMid")] == 2
    assert reader.report.dropped == {"joint frame not connected to 'kinect_link'": 1}


def test_pose_array_with_joint_order(tmp_path: Path) -> None:
    t, header, _, pose = _ros2_types()
    path = tmp_path / "poses"
    points = np.arange(12.0).reshape(4, 3) / 10
    messages = [
        (
            "/skeleton",
            "geometry_msgs/msg/PoseArray",
            START_NS + k,
            t["geometry_msgs/msg/PoseArray"](
                header=header(START_NS + 100 + k, "base_link"), poses=[pose(p + k) for p in points]
            ),
        )
        for k in range(2)
    ]
    _write_ros2(path, messages)
    with pytest.raises(ConversionError, match="give a mapping TOML with order"):
        read(path)
    mapping = tmp_path / "order.toml"
    mapping.write_text('order = ["Head", "", "HandLeft"]\nbones = [["Head", "HandLeft"]]\n')
    table, reader = read(path, mapping=mapping)
    assert reader.meta.skeleton.joints == ("Head", "HandLeft")
    assert reader.meta.skeleton.bones == ((0, 1),)
    np.testing.assert_allclose(positions_array(table)[1], points[[0, 2]] + 1, atol=1e-6)
    assert table["timestamp_ns"].to_pylist() == [START_NS + 100, START_NS + 101]  # header stamps
    assert reader.report.dropped == {"pose beyond the mapping's order": 2}
    with pytest.raises(ConversionError, match="fixed_frame applies to tf skeletons"):
        read(path, mapping=mapping, fixed_frame="map")


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('skeleton = "kinect_v2"\n[joints]\nhead = "Nose"\n', "no joint 'Nose'"),
        ('skeleton = "kinect_v2"\norder = ["Bogus"]\n', "no joint 'Bogus'"),
        ('frame = "(unclosed"\n[joints]\na = "a"\n', "not a regular expression"),
        ('colour = 1\n[joints]\na = "a"\n', "unknown mapping key 'colour'"),
        ("[joints]\n", "needs \\[joints\\]"),
    ],
)
def test_bad_mappings(tmp_path: Path, text: str, words: str) -> None:
    mapping = tmp_path / "bad.toml"
    mapping.write_text(text)
    with pytest.raises(ConversionError, match=words):
        RosbagReader(tmp_path / "unused.bag", mapping=mapping)


def test_topic_selection(tmp_path: Path) -> None:
    motion = wave_motion(4)
    tf_bag, marker_bag = tmp_path / "tf.bag", tmp_path / "markers.bag"
    write_ros_bag(tf_bag, motion, "openni_tf")
    write_ros_bag(marker_bag, motion, "azure_markers")
    with open_reader(tf_bag, topic="/tf") as reader:
        assert reader.meta.skeleton is KINECT_V2
    with pytest.raises(ConversionError, match=r"'/nothing' is not a skeleton topic .*topics: /tf "):
        open_reader(tf_bag, topic="/nothing").__enter__()
    with pytest.raises(ConversionError, match="a mapping applies to tf and PoseArray"):
        mapping = tmp_path / "m.toml"
        mapping.write_text('[joints]\na = "a"\n')
        read(marker_bag, mapping=mapping)


def _one_line_error(path: Path, *words: str) -> None:
    result = runner.invoke(app, ["convert", str(path), "-o", str(path.parent / "out.arrow")])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"kinlog: error: {path}: "), lines
    for word in words:
        assert word in lines[0]
    assert not (path.parent / "out.arrow").exists()


def test_truncated_and_damaged_bags(tmp_path: Path) -> None:
    motion = wave_motion(60, n_bodies=2)
    ros1, ros2 = tmp_path / "whole.bag", tmp_path / "whole_mcap"
    write_ros_bag(ros1, motion, "openni_tf", compression="lz4")
    write_ros_bag(ros2, motion, "azure_markers", ros=2, storage="mcap")
    data = ros1.read_bytes()
    cut = tmp_path / "cut" / "cut.bag"
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) * 2 // 3])
    _one_line_error(cut, "opening the bag", "truncated or damaged")
    storage = next(ros2.glob("*.mcap"))
    cut_mcap = tmp_path / "cut" / "cut.mcap"
    cut_mcap.write_bytes(storage.read_bytes()[:-100])
    _one_line_error(cut_mcap, "opening the bag")
    garbled = bytearray(data)  # the index survives, a chunk's lz4 data does not
    garbled[6000:6064] = b"\xff" * 64
    damaged = tmp_path / "cut" / "damaged.bag"
    damaged.write_bytes(bytes(garbled))
    _one_line_error(damaged, "message 1 of /tf", "damaged bag")
    shutil.rmtree(ros2)
