"""The fused skeleton as a ROS 2 bag, for RViz, Foxglove and ``ros2 bag play``.

``export_ros2`` writes a bag folder the way ``ros2 bag record`` does (``metadata.yaml`` and
one storage file: sqlite3 ``.db3``, or ``.mcap`` with ``storage="mcap"``; through rosbags'
writer, ROS 2 Humble message definitions), holding:

- ``/tf_static`` (``tf2_msgs/msg/TFMessage``): one message at the session's start with the
  pose of every source's sensor frame (named after the source) and of the session's global
  frame (``kinlog_global``) in the world frame ``kinlog_world``;
- ``/kinlog/fused/markers`` (``visualization_msgs/msg/MarkerArray``): one message per fusion
  grid frame, one SPHERE marker per fused joint with a position, in ``kinlog_world``, header
  stamp = the grid time on the session clock. Marker ids follow the Azure Kinect ROS
  driver's convention that kinlog's own ROS reader expects: ``id = body_id * 100 + k4abt
  joint index`` (:data:`AZURE_ID_STRIDE`, as ``converters.rosbag`` reads it); a Kinect v2
  fused skeleton's joints take the index of their k4abt counterpart (``AZURE_TO_KINECT_V2``),
  so the bag reads back as an ``azure_kinect`` stream whose mapped joints are the fused ones.
  The fused body is body 0; namespace ``kinlog/fused``; a joint never observed has no marker
  (read back: not tracked). Orientation is the identity (the fused stream has none).

The world frame is the lab frame on the floor with z up, as ROS wants (``frame="camera"``:
the global frame turned z up by the reference's convention); kinlog's reader marks a
MarkerArray outside ``depth_camera_link`` as ``ros_z_up``. Times before 0 on the session
clock are clamped to 0 (ROS times are unsigned), as in the MCAP export.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from converters.errors import ConversionError
from converters.kinlog_mcap import SCENE_FRAME, quaternion_xyzw
from converters.rosbag.compose import compose_message as message
from converters.skeletons import AZURE_KINECT, AZURE_TO_KINECT_V2, KINECT_V2
from fusion import FusionConfig
from kinlog.errors import KinlogError
from kinlog.io.frames import output_frame
from kinlog.io.interchange import GLOBAL_FRAME, scene_transforms, session_start_ns
from kinlog.session.directory import Session

STORAGES = ("sqlite3", "mcap")
TF_STATIC = "/tf_static"
MARKER_TOPIC = "/kinlog/fused/markers"
TF_TYPE = "tf2_msgs/msg/TFMessage"
MARKER_ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"
MARKER_NS = "kinlog/fused"
FUSED_BODY = 0
AZURE_ID_STRIDE = 100
"""Marker id = body id * 100 + joint index: the Azure Kinect ROS driver's convention, which
``converters.rosbag`` reads (tests/test_export_lab.py reads the export back through it)."""
_SPHERE, _ADD = 2, 0
_SPHERE_M = 0.05
_LIFETIME_NS = 200_000_000


def k4abt_indices(joints: tuple[str, ...]) -> np.ndarray:
    """The k4abt joint index of each fused joint (Kinect v2 names through
    ``AZURE_TO_KINECT_V2``, k4abt names as they are): the marker id's joint part."""
    if joints == KINECT_V2.joints:
        return np.array([AZURE_KINECT.index(AZURE_TO_KINECT_V2[j]) for j in joints])
    if joints == AZURE_KINECT.joints:
        return np.arange(len(joints))
    raise KinlogError("the ROS 2 export needs a kinect_v2 or azure_kinect fused skeleton")




def _stamp(store: Typestore, t_ns: int) -> Any:
    sec, nanosec = divmod(max(int(t_ns), 0), 1_000_000_000)
    return message(store, "builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)


def _header(store: Typestore, t_ns: int, frame_id: str) -> Any:
    return message(store, "std_msgs/msg/Header", stamp=_stamp(store, t_ns), frame_id=frame_id)


def _xyz(store: Typestore, typename: str, p: np.ndarray) -> Any:
    return message(store, typename, x=float(p[0]), y=float(p[1]), z=float(p[2]))


def tf_message(store: Typestore, poses: dict[str, np.ndarray], t_ns: int) -> Any:
    """A TFMessage with every ``child -> 4x4 pose in kinlog_world``."""
    transforms = []
    for child, pose in poses.items():
        x, y, z, w = quaternion_xyzw(pose[:3, :3])
        rotation = message(store, "geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)
        translation = _xyz(store, "geometry_msgs/msg/Vector3", pose[:3, 3])
        transform = message(
            store, "geometry_msgs/msg/Transform", rotation=rotation, translation=translation
        )
        transforms.append(message(store, "geometry_msgs/msg/TransformStamped",
                                  header=_header(store, t_ns, SCENE_FRAME),
                                  child_frame_id=child, transform=transform))  # fmt: skip
    return message(store, TF_TYPE, transforms=transforms)


class MarkerArrays:
    """Builds the MarkerArray of each frame from one template marker (every field but the
    header, id and pose filled once: building a Marker's defaults costs far more than
    replacing three fields)."""

    def __init__(self, store: Typestore, indices: np.ndarray, body: int = FUSED_BODY) -> None:
        self.store, self.indices, self.body = store, indices, body
        scale = message(store, "geometry_msgs/msg/Vector3", x=_SPHERE_M, y=_SPHERE_M, z=_SPHERE_M)
        color = message(store, "std_msgs/msg/ColorRGBA", r=0.12, g=0.47, b=0.71, a=1.0)
        lifetime = message(store, "builtin_interfaces/msg/Duration", sec=0, nanosec=_LIFETIME_NS)
        self.template = message(store, "visualization_msgs/msg/Marker", ns=MARKER_NS,
                                type=_SPHERE, action=_ADD, scale=scale, color=color,
                                lifetime=lifetime)  # fmt: skip
        self.identity = message(store, "geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)
        self.point = store.types["geometry_msgs/msg/Point"]
        self.pose = store.types["geometry_msgs/msg/Pose"]
        self.array = store.types[MARKER_ARRAY_TYPE]

    def __call__(self, t_ns: int, points: np.ndarray) -> Any:
        """A MarkerArray of one body: a SPHERE per joint of ``points`` (J, 3) that is finite,
        id = body * 100 + its k4abt index."""
        header = _header(self.store, t_ns, SCENE_FRAME)
        markers = [
            dataclasses.replace(
                self.template,
                header=header,
                id=int(self.body * AZURE_ID_STRIDE + self.indices[j]),
                pose=self.pose(position=self.point(x=float(points[j, 0]), y=float(points[j, 1]),
                                                   z=float(points[j, 2])),
                               orientation=self.identity),
            )
            for j in np.flatnonzero(np.isfinite(points).all(axis=1))
        ]  # fmt: skip
        return self.array(markers=markers)


def export_ros2(
    session: Session,
    path: Path,
    method: str = "default",
    config: FusionConfig | None = None,
    frame: str = "lab",
    storage: str = "sqlite3",
) -> dict[str, object]:
    """Write the fused skeleton of ``method`` and the sensors' frames as a ROS 2 bag folder
    ``path`` (see the module docstring), ``storage`` ``sqlite3`` (``.db3``, the ROS 2
    default) or ``mcap``; the folder appears whole or not at all."""
    path = Path(path)
    if storage not in STORAGES:
        raise KinlogError(f"unknown ROS 2 storage {storage!r}; give one of {', '.join(STORAGES)}")
    if path.exists():
        raise KinlogError(f"{path}: exists; a ROS 2 bag is a new folder (as ros2 bag record)")
    where = output_frame(session, frame, z_up=True)
    poses = scene_transforms(session, where)
    world_from_global = poses[GLOBAL_FRAME]
    indices = k4abt_indices(session.skeleton.joints)
    store = get_typestore(Stores.ROS2_HUMBLE)
    arrays = MarkerArrays(store, indices)
    start = session_start_ns(session)
    frames = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        bag = staging / path.name
        plugin = StoragePlugin[storage.upper()]
        with Writer(bag, version=9, storage_plugin=plugin) as writer:
            tf = writer.add_connection(TF_STATIC, TF_TYPE, typestore=store)
            markers = writer.add_connection(MARKER_TOPIC, MARKER_ARRAY_TYPE, typestore=store)
            writer.write(tf, max(start, 0),
                         store.serialize_cdr(tf_message(store, poses, start), TF_TYPE))  # fmt: skip
            for block in session.run(method, config):
                fused = block.arrays[method]
                for t_ns, position in zip(fused.t_ns.tolist(), fused.position, strict=True):
                    points = position @ world_from_global[:3, :3].T + world_from_global[:3, 3]
                    doc = arrays(t_ns, points)
                    writer.write(markers, max(t_ns, 0),
                                 store.serialize_cdr(doc, MARKER_ARRAY_TYPE))  # fmt: skip
                    frames += 1
        os.replace(bag, path)
    except OSError as err:
        raise ConversionError(path, f"cannot write: {err.strerror or err}") from err
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {
        "path": str(path),
        "topics": {TF_STATIC: 1, MARKER_TOPIC: frames},
        "frames": frames,
        "storage": storage,
        "marker_ids": "body * 100 + k4abt joint index",
        "transforms": list(poses),
        **where.to_dict(),
    }
