"""Generated sample captures in the real file formats, so kinlog runs with nothing downloaded.

A small procedural motion (a person swaying and waving the right arm in front of a Kinect v2)
is written as an NTU RGB+D ``.skeleton`` dump, a KinectReader CSV or an Azure Kinect CSV, or
as a ROS bag the way openni_tracker or the Azure Kinect ROS driver publish it. The arrays
behind a file are returned too, so tests check converters by round trip against the numbers
that went in, and benchmarks can make a dump of any size. (``write_c3d`` is the exports' C3D
writer, re-exported here beside the other sample writers.)
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from converters.rosbag.compose import compose_message as ros_message
from converters.skeletons import AZURE_KINECT, KINECT_V2, joint_map
from kinlog.io.interchange import write_c3d as write_c3d

# A standing Kinect v2 skeleton relative to SpineBase, metres, Kinect v2 camera axes
# (x to the sensor's left, y up, z away from it); the person faces the sensor, so their left
# side is at negative x.
_REST_POSE = {
    "SpineBase": (0.0, 0.0, 0.0), "SpineMid": (0.0, 0.28, 0.01), "Neck": (0.0, 0.55, 0.0),
    "Head": (0.0, 0.68, 0.0), "SpineShoulder": (0.0, 0.48, 0.01),
    "ShoulderLeft": (-0.17, 0.45, 0.02), "ElbowLeft": (-0.21, 0.19, 0.03),
    "WristLeft": (-0.23, -0.04, 0.0), "HandLeft": (-0.23, -0.12, -0.01),
    "HandTipLeft": (-0.23, -0.20, -0.02), "ThumbLeft": (-0.20, -0.13, -0.04),
    "HipLeft": (-0.08, -0.04, 0.0), "KneeLeft": (-0.09, -0.47, -0.01),
    "AnkleLeft": (-0.09, -0.87, 0.03), "FootLeft": (-0.09, -0.93, -0.06),
}  # fmt: skip
_RIGHT_ARM = ["ElbowRight", "WristRight", "HandRight", "HandTipRight", "ThumbRight"]


def _rest_pose() -> np.ndarray:
    """(25, 3) rest pose, the right side mirrored from the left."""
    pose = np.zeros((KINECT_V2.n_joints, 3))
    for name, xyz in _REST_POSE.items():
        pose[KINECT_V2.index(name)] = xyz
        if "Left" in name:
            pose[KINECT_V2.index(name.replace("Left", "Right"))] = (-xyz[0], xyz[1], xyz[2])
    return pose


@dataclass
class SampleMotion:
    """A generated recording: per frame and body, joint positions and tracking states."""

    positions: np.ndarray  # (frames, bodies, 25, 3) metres, Kinect v2 camera space
    tracking_state: np.ndarray  # (frames, bodies, 25) uint8
    present: np.ndarray  # (frames, bodies) bool: is the body in that frame
    rate_hz: float = 30.0

    @property
    def n_frames(self) -> int:
        """Frames in the recording, including frames where no body is present."""
        return self.positions.shape[0]


def wave_motion(
    n_frames: int = 300,
    n_bodies: int = 1,
    seed: int = 0,
    rate_hz: float = 30.0,
    noise_seed: int | None = None,
) -> SampleMotion:
    """A person 2.5 m in front of the sensor, swaying and raising and lowering the right arm.

    Both follow smooth random curves (``seed``), so the motion never repeats and clock
    offsets between sensors are identifiable from it. Depth
    noise of 3 mm and about 2 % of joints inferred (displaced a few cm, as the SDK's guesses
    are) come from ``noise_seed`` (default ``seed``): the same motion seen by two sensors is
    the same ``seed`` with two noise seeds. With several bodies each further one stands 0.8 m
    to the side and is absent for a stretch, so multi-body and empty-frame paths are exercised.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / rate_hz
    pose = np.broadcast_to(_rest_pose(), (n_frames, KINECT_V2.n_joints, 3)).copy()
    shoulder = pose[:, KINECT_V2.index("ShoulderRight")][:, None, :]
    arm = [KINECT_V2.index(j) for j in _RIGHT_ARM]
    angle = 1.3 * _smooth_random(rng, t, knot_s=0.6)  # arm raised 0 .. 1.3 rad, at random
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    rel = pose[:, arm] - shoulder
    pose[:, arm, 0] = shoulder[:, :, 0] + c * rel[:, :, 0] - s * rel[:, :, 1]
    pose[:, arm, 1] = shoulder[:, :, 1] + s * rel[:, :, 0] + c * rel[:, :, 1]
    # Sway up to 5 cm side to side while drifting towards the sensor at 1 cm/s.
    sway_x = 0.1 * (_smooth_random(rng, t, knot_s=2.0) - 0.5)
    sway = np.stack([sway_x, np.zeros_like(t), -0.01 * t], axis=1)
    base = np.array([0.0, 0.1, 2.5]) + sway
    positions = np.empty((n_frames, n_bodies, KINECT_V2.n_joints, 3))
    for b in range(n_bodies):
        positions[:, b] = pose + base[:, None, :] + np.array([0.8 * b, 0.0, 0.3 * b])
    rng = np.random.default_rng(seed if noise_seed is None else noise_seed)
    positions += rng.normal(0.0, 0.003, positions.shape)
    tracking = np.full(positions.shape[:3], 2, dtype=np.uint8)
    inferred = rng.random(tracking.shape) < 0.02
    tracking[inferred] = 1
    positions[inferred] += rng.normal(0.0, 0.03, (int(np.count_nonzero(inferred)), 3))
    present = np.ones((n_frames, n_bodies), dtype=bool)
    if n_bodies > 1:
        present[n_frames // 3 : n_frames // 2, 1:] = False
    return SampleMotion(positions, tracking, present, rate_hz)


def _smooth_random(rng: np.random.Generator, t: np.ndarray, knot_s: float) -> np.ndarray:
    """A smooth random curve in [0, 1]: uniform knots every ``knot_s``, eased between them
    (cosine interpolation, so velocity is continuous). Never periodic, so the motion it drives
    identifies clock offsets between sensors."""
    if len(t) == 0:
        return t
    knots = rng.uniform(0.0, 1.0, int(t[-1] / knot_s) + 2)
    i = np.minimum((t / knot_s).astype(int), len(knots) - 2)
    frac = t / knot_s - i
    ease = 0.5 - 0.5 * np.cos(np.pi * frac)
    return knots[i] + (knots[i + 1] - knots[i]) * ease


def _pixels(xyz: np.ndarray, f: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole projection with Kinect v2 nominal intrinsics (x left, y up in camera space)."""
    return np.stack([cx - f * xyz[..., 0] / xyz[..., 2], cy - f * xyz[..., 1] / xyz[..., 2]], -1)


def write_ntu(path: str | Path, motion: SampleMotion, body_ids: list[int] | None = None) -> None:
    """Write ``motion`` as an NTU RGB+D ``.skeleton`` file, LF line ends, NTU field order."""
    ids = body_ids or [72057594037931101 + 7 * b for b in range(motion.positions.shape[1])]
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"{motion.n_frames}\n")
        for k in range(motion.n_frames):
            bodies = np.flatnonzero(motion.present[k])
            fh.write(f"{len(bodies)}\n")
            for b in bodies:
                _write_ntu_body(fh, ids[b], motion.positions[k, b], motion.tracking_state[k, b])


def _write_ntu_body(fh: TextIO, body_id: int, xyz: np.ndarray, state: np.ndarray) -> None:
    fh.write(f"{body_id} 0 1 1 1 1 0 0.01 -0.02 2\n{len(xyz)}\n")
    depth = _pixels(xyz, 365.0, 256.0, 212.0)
    color = _pixels(xyz, 1060.0, 960.0, 540.0)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(xyz), 1))
    table = np.column_stack([xyz, depth, color, quat, state])
    fh.write("".join(
        "{:.7g} {:.7g} {:.7g} {:.6g} {:.6g} {:.6g} {:.6g} {:.7g} {:.7g} {:.7g} {:.7g} {:d}\n"
        .format(*row[:11], int(row[11])) for row in table
    ))  # fmt: skip


def write_kinect_csv(path: str | Path, motion: SampleMotion, start_ticks: int = 31867373716,
                     frames: Sequence[int] | None = None) -> None:  # fmt: skip
    """Write body 0 of ``motion`` as a KinectReader CSV (100 ns ticks, trailing comma).

    ``frames`` lists the frames to write, in file order (default: all): leaving some out
    drops them, repeating one duplicates it, reordering makes out-of-order timestamps.
    """
    period_ticks = round(1e7 / motion.rate_hz)
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        for k in range(motion.n_frames) if frames is None else frames:
            if not motion.present[k, 0]:
                continue
            cols = np.column_stack([motion.positions[k, 0], motion.tracking_state[k, 0]])
            fields = ",".join(f"{x:.6g},{y:.6g},{z:.6g},{int(s)}" for x, y, z, s in cols)
            fh.write(f"{start_ticks + k * period_ticks},{fields},\n")


# Kinect v2 camera axes (x left, y up) to the Azure depth camera's (x right, y down), m -> mm.
_TO_AZURE_MM = np.array([-1000.0, -1000.0, 1000.0])


def _azure_sources() -> np.ndarray:
    """For each k4abt joint, the Kinect v2 joint it is generated from: its counterpart in
    AZURE_TO_KINECT_V2, or for joints Kinect v2 lacks (clavicles, face) its parent's."""
    to_v2 = joint_map(AZURE_KINECT, KINECT_V2)
    source_of = np.zeros(AZURE_KINECT.n_joints, dtype=int)
    source_of[to_v2] = np.arange(len(to_v2))
    parents = {b: a for a, b in AZURE_KINECT.bones}
    mapped = set(to_v2.tolist())
    for j in range(AZURE_KINECT.n_joints):  # parents precede children in k4abt order
        if j not in mapped:
            source_of[j] = source_of[parents[j]]
    return source_of


def write_azure_csv(
    path: str | Path,
    motion: SampleMotion,
    sep: str = ";",
    start_us: int = 2200200,
    frames: Sequence[int] | None = None,
) -> None:
    """Write ``motion`` as an Azure Kinect positions CSV (mm, k4abt's 32 joints).

    ``frames`` as for :func:`write_kinect_csv`: which frames, in which order.
    k4abt joints come from their Kinect v2 counterparts (AZURE_TO_KINECT_V2 inverted);
    the joints Kinect v2 lacks (clavicles, face) are placed at their parent's position.
    Axes go to the depth camera's (x right, y down): x and y change sign.
    """
    source_of = _azure_sources()
    header = ["timestamp", "body_idx"] + [
        f"{name} ({c})" for name in AZURE_KINECT.joints for c in "cxyz"
    ]
    confidence = np.array([0, 1, 3], dtype=int)  # tracking state -> a k4abt level
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write(sep.join(header) + "\n")
        for k in range(motion.n_frames) if frames is None else frames:
            ts = start_us + round(k * 1e6 / motion.rate_hz)
            for b in np.flatnonzero(motion.present[k]):
                mm = motion.positions[k, b][source_of] * _TO_AZURE_MM
                levels = confidence[motion.tracking_state[k, b][source_of]]
                cells = sep.join(
                    f"{c:d}{sep}{x:.6f}{sep}{y:.6f}{sep}{z:.6f}"
                    for c, (x, y, z) in zip(levels, mm, strict=True)
                )
                fh.write(f"{ts}{sep}{b + 1}{sep}{cells}\n")


def write_large_ntu(path: str | Path, target_bytes: int, seed: int = 0) -> int:
    """An NTU dump of about ``target_bytes``: 100 s of two-body motion, repeated.

    Writing every frame afresh runs at ~10 MB/s; repeating one generated block of text is
    I/O bound, and a converter's work per byte is the same. Returns the frame count.
    """
    path = Path(path)
    block_frames = 3000
    write_ntu(path, wave_motion(block_frames, n_bodies=2, seed=seed))
    body = path.read_text().split("\n", 1)[1]
    repeats = max(1, round(target_bytes / len(body)))
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write(f"{block_frames * repeats}\n")
        for _ in range(repeats):
            fh.write(body)
    return block_frames * repeats


def write_motive_csv(
    path: str | Path,
    points: dict[str, np.ndarray],
    rate_hz: float = 120.0,
    units: str = "Millimeters",
    kinds: dict[str, str] | None = None,
    rotations: dict[str, np.ndarray] | None = None,
    parents: dict[str, str] | None = None,
) -> None:
    """Write points (name -> (F, 3) metres, NaN = occluded) as a Motive 1.23 CSV export.

    ``kinds`` gives an entity's Type (default ``Marker``); ``rotations`` (name -> (F, 4)
    quaternions x, y, z, w as Motive orders them) adds Rotation columns; ``parents`` adds a
    Parent row. Occluded values are empty cells, as Motive writes them.
    """
    scale = {"Millimeters": 1e3, "Centimeters": 1e2, "Meters": 1.0}[units]
    kinds, rotations, parents = kinds or {}, rotations or {}, parents or {}
    columns: list[tuple[str, str, str, str, np.ndarray]] = []  # type, name, field, axis, data
    for name, xyz in points.items():
        kind = kinds.get(name, "Marker")
        for a, axis in enumerate("XYZ"):
            columns.append((kind, name, "Position", axis, xyz[:, a] * scale))
        if name in rotations:
            for a, axis in enumerate("XYZW"):
                columns.append((kind, name, "Rotation", axis, rotations[name][:, a]))
    n = len(next(iter(points.values())))
    rows = [
        f"Format Version,1.23,Take Name,generated,Capture Frame Rate,{rate_hz:.6f},"
        f"Export Frame Rate,{rate_hz:.6f},Total Exported Frames,{n},Rotation Type,"
        f"Quaternion,Length Units,{units},Coordinate Space,Global",
        "",
        ",Type," + ",".join(c[0] for c in columns),
        ",Name," + ",".join(c[1] for c in columns),
        ",ID," + ",".join(f'"{i}"' for i in range(len(columns))),
    ]
    if parents:
        rows.append(",Parent," + ",".join(parents.get(c[1], "") for c in columns))
    rows.append(",," + ",".join(c[2] for c in columns))
    rows.append("Frame,Time (Seconds)," + ",".join(c[3] for c in columns))
    data = np.column_stack([c[4] for c in columns])
    for k in range(n):
        cells = ["" if np.isnan(v) else f"{v:.6f}" for v in data[k]]
        rows.append(f"{k},{k / rate_hz:.6f}," + ",".join(cells))
    Path(path).write_text("\n".join(rows) + "\n")


def write_azure_json(path: str | Path, motion: SampleMotion) -> None:
    """Write ``motion`` as an Azure Kinect offline_processor JSON (sorted keys, indented, as
    the SDK sample writes it; mm, depth camera axes; k4abt joints from their Kinect v2
    counterparts as in :func:`write_azure_csv`)."""
    source_of = _azure_sources()
    frames = []
    for k in range(motion.n_frames):
        bodies = [{"body_id": int(b) + 1,
                   "joint_positions": (motion.positions[k, b][source_of] * _TO_AZURE_MM).tolist(),
                   "joint_orientations": [[1.0, 0.0, 0.0, 0.0]] * AZURE_KINECT.n_joints}
                  for b in np.flatnonzero(motion.present[k])]  # fmt: skip
        frames.append({"bodies": bodies, "frame_id": k, "num_bodies": len(bodies),
                       "timestamp_usec": round(k * 1e6 / motion.rate_hz)})  # fmt: skip
    doc = {"bone_list": [list(b) for b in AZURE_KINECT.bone_names()], "frames": frames,
           "joint_names": list(AZURE_KINECT.joints), "k4abt_sdk_version": "1.1.2",
           "source_file": "generated.mkv"}  # fmt: skip
    Path(path).write_text(json.dumps(doc, indent=4, sort_keys=True))


# openni_tracker's tf frames: the NiTE joint name -> the Kinect v2 joint it follows. NiTE runs
# with the depth mirror off there and names sides for a mirrored image, so "left_*" frames
# follow the person's right side.
OPENNI_FRAMES = {
    "head": "Head", "neck": "Neck", "torso": "SpineMid",
    "left_shoulder": "ShoulderRight", "left_elbow": "ElbowRight", "left_hand": "HandRight",
    "right_shoulder": "ShoulderLeft", "right_elbow": "ElbowLeft", "right_hand": "HandLeft",
    "left_hip": "HipRight", "left_knee": "KneeRight", "left_foot": "FootRight",
    "right_hip": "HipLeft", "right_knee": "KneeLeft", "right_foot": "FootLeft",
}  # fmt: skip
OPENNI_FRAME = "openni_depth_frame"
_TO_ROS_AXES = [2, 0, 1]  # Kinect v2 (x left, y up, z forward) -> ROS (x forward, y left, z up)
_TF = "tf2_msgs/msg/TFMessage"
_MARKERS = "visualization_msgs/msg/MarkerArray"


def _ros_store(ros: int) -> Typestore:
    """ROS 2 Humble's type store, or ROS 1 Noetic's with the tf2 message it lacks."""
    if ros == 2:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", _TF))
    return store




def _ros_header(store: Typestore, t_ns: int, frame_id: str) -> Any:
    sec, nanosec = divmod(t_ns, 1_000_000_000)
    stamp = ros_message(store, "builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
    return ros_message(store, "std_msgs/msg/Header", stamp=stamp, frame_id=frame_id)


def _ros_pose(store: Typestore, xyz: np.ndarray, xyzw: Sequence[float] = (0, 0, 0, 1)) -> Any:
    x, y, z = (float(v) for v in xyz)
    qx, qy, qz, qw = (float(v) for v in xyzw)
    return ros_message(
        store,
        "geometry_msgs/msg/Pose",
        position=ros_message(store, "geometry_msgs/msg/Point", x=x, y=y, z=z),
        orientation=ros_message(store, "geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw),
    )


def _tf_message(store: Typestore, t_ns: int, parent: str, child: str, pose: Any) -> Any:
    transform = ros_message(
        store,
        "geometry_msgs/msg/Transform",
        rotation=pose.orientation,
        translation=ros_message(
            store,
            "geometry_msgs/msg/Vector3",
            x=pose.position.x,
            y=pose.position.y,
            z=pose.position.z,
        ),
    )
    stamped = ros_message(
        store,
        "geometry_msgs/msg/TransformStamped",
        transform=transform,
        header=_ros_header(store, t_ns, parent),
        child_frame_id=child,
    )
    return ros_message(store, _TF, transforms=[stamped])


def _openni_messages(
    store: Typestore,
    motion: SampleMotion,
    start_ns: int,
    spacing_ns: int,
    mount: tuple[Sequence[float], Sequence[float]] | None,
) -> Iterator[tuple[str, str, int, Any]]:
    """openni_tracker: one tf message per joint frame, each stamped ``spacing_ns`` after the
    one before (it calls ``ros::Time::now()`` per joint), users numbered from 1."""
    if mount is not None:
        pose = _ros_pose(store, np.asarray(mount[0]), mount[1])
        yield (
            "/tf_static",
            _TF,
            start_ns,
            _tf_message(store, start_ns, "camera_link", OPENNI_FRAME, pose),
        )
    joints = [(nite, KINECT_V2.index(v2)) for nite, v2 in OPENNI_FRAMES.items()]
    for k in range(motion.n_frames):
        t_frame = start_ns + round(k * 1e9 / motion.rate_hz)
        for n, b in enumerate(np.flatnonzero(motion.present[k])):
            for i, (nite, j) in enumerate(joints):
                t_ns = t_frame + (n * len(joints) + i) * spacing_ns
                pose = _ros_pose(store, motion.positions[k, b, j][_TO_ROS_AXES])
                yield (
                    "/tf",
                    _TF,
                    t_ns,
                    _tf_message(store, t_ns, OPENNI_FRAME, f"{nite}_{b + 1}", pose),
                )


def _azure_marker_messages(
    store: Typestore, motion: SampleMotion, start_ns: int
) -> Iterator[tuple[str, str, int, Any]]:
    """The Azure Kinect ROS driver: a MarkerArray per frame, one SPHERE per k4abt joint with
    id = body id * 100 + joint index, in metres in ``depth_camera_link``, bodies from 1."""
    template = ros_message(store, "visualization_msgs/msg/Marker", type=2, action=0)
    source_of = _azure_sources()
    for k in range(motion.n_frames):
        t_ns = start_ns + round(k * 1e9 / motion.rate_hz)
        header = _ros_header(store, t_ns, "depth_camera_link")
        markers = [
            dataclasses.replace(
                template, header=header, id=(b + 1) * 100 + j, pose=_ros_pose(store, xyz)
            )
            for b in np.flatnonzero(motion.present[k])
            for j, xyz in enumerate(motion.positions[k, b][source_of] * _TO_AZURE_MM / 1e3)
        ]
        yield "/body_tracking_data", _MARKERS, t_ns, ros_message(store, _MARKERS, markers=markers)


def write_ros_bag(
    path: str | Path,
    motion: SampleMotion,
    kind: str = "openni_tf",
    ros: int = 1,
    compression: str | None = None,
    storage: str = "sqlite3",
    start_ns: int = 1_700_000_000_000_000_000,
    joint_spacing_ns: int = 0,
    mount: tuple[Sequence[float], Sequence[float]] | None = None,
) -> None:
    """Write ``motion`` as a ROS bag the way a tracker node publishes it (replacing ``path``).

    ``kind``: ``openni_tf`` (openni_tracker: tf frames ``<joint>_<user>`` under
    ``openni_depth_frame``, see :data:`OPENNI_FRAMES`; ``mount`` = (translation, quaternion
    x, y, z, w) of that frame in ``camera_link``, on ``/tf_static``) or ``azure_markers`` (the
    Azure Kinect ROS driver's ``/body_tracking_data``). ``ros`` 1 writes a ``.bag`` with
    ``compression`` None, ``"bz2"`` or ``"lz4"``; ``ros`` 2 a bag directory with ``storage``
    ``"sqlite3"`` or ``"mcap"``. Stamps are Unix time from ``start_ns``.
    """
    path = Path(path)
    if path.is_dir():
        shutil.rmtree(path)
    path.unlink(missing_ok=True)
    store = _ros_store(ros)
    messages = (
        _openni_messages(store, motion, start_ns, joint_spacing_ns, mount)
        if kind == "openni_tf"
        else _azure_marker_messages(store, motion, start_ns)
    )
    if ros == 1:
        writer: Any = Ros1Writer(path)
        if compression is not None:
            writer.set_compression(Ros1Writer.CompressionFormat[compression.upper()])
        serialize = store.serialize_ros1
    else:
        writer = Ros2Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
        serialize = store.serialize_cdr
    connections: dict[str, Any] = {}
    with writer:
        for topic, msgtype, t_ns, message in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], t_ns, serialize(message, msgtype))
