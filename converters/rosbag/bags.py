"""Bag files themselves: what they are (sniffing) and opening them through rosbags, a bag
that cannot be opened refused as one `ConversionError`."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from converters.errors import ConversionError
from converters.kinlog_mcap import mcap_profile

FORMAT_ROS1 = "ros1_bag"
FORMAT_ROS2 = "ros2_bag"
OPTIONS = frozenset({"topic", "mapping", "fixed_frame"})
ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
TF_TYPES = frozenset({"tf/msg/tfMessage", "tf2_msgs/msg/TFMessage"})
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
TF_STATIC = "/tf_static"
STAMP_TOLERANCE_MS = 5.0
AZURE_ID_STRIDE = 100  # the Azure ROS driver's marker id: body id * 100 + joint index
AZURE_DEPTH_FRAME = "depth_camera_link"
_MARKER_ADD = 0
_MAX_TF_DEPTH = 64  # deeper chains are cycles in a damaged tree
_KINDS = {MARKER_ARRAY: "markers", POSE_ARRAY: "poses", **{t: "tf" for t in TF_TYPES}}
"""The exceptions seen from damaged bags in the fuzz campaign; sqlite (apsw.CorruptError)
and decompressor errors share no base with them, so the reader catches any ``Exception``
from rosbags and names these as the known ones."""


def sniff_ros1(head: bytes) -> bool:
    """True for a ROS 1 bag (format 2.0, the only one rosbags reads)."""
    return head.startswith(ROS1_MAGIC)


def sniff_ros2(head: bytes) -> bool:
    """True for a ROS 2 storage file: rosbag2's sqlite3 tables, or MCAP with profile ros2."""
    if head.startswith(SQLITE_MAGIC):
        return b"CREATE TABLE messages" in head and b"CREATE TABLE topics" in head
    return mcap_profile(head) == "ros2"


def is_ros2_directory(path: Path) -> bool:
    """True for a ROS 2 bag directory: one holding rosbag2's ``metadata.yaml``."""
    meta = path / "metadata.yaml"
    try:
        with open(meta, "rb") as fh:
            return b"rosbag2_bagfile_information" in fh.read(4096)
    except OSError:
        return False


def is_bag(path: Path) -> bool:
    """True for anything this module reads: a ROS 2 bag directory or a bag file."""
    if path.is_dir():
        return is_ros2_directory(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(64 * 1024)
    except OSError:
        return False
    return sniff_ros1(head) or sniff_ros2(head)


@contextmanager
def open_bag(path: Path) -> Iterator[AnyReader]:
    """An opened ``AnyReader``; failures to open are a one-line :class:`ConversionError`."""
    try:
        bag = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        bag.open()
    except Exception as err:  # rosbags, sqlite (apsw), yaml, zstd: all mean damaged
        hint = (
            "; a ROS 1 bag cut short loses the index at its end: 'rosbag reindex' may recover it"
            if "index" in str(err).lower()
            else ""
        )
        raise ConversionError(
            path,
            f"not a readable bag (truncated or damaged?): {type(err).__name__}: "
            f"{str(err)[:200]}{hint}",
            "opening the bag",
        ) from err
    try:
        yield bag
    finally:
        with suppress(Exception):
            bag.close()


def bag_topics(path: Path) -> dict[str, Any]:
    """What ``kinlog inspect BAG --json`` prints: ``{"format", "topics": [{name, type,
    count}]}``, topics by name; a topic recorded with several types says so."""
    with open_bag(path) as bag:
        topics = [
            {"name": name, "type": info.msgtype or "(several types)", "count": info.msgcount}
            for name, info in sorted(bag.topics.items())
        ]
        return {"format": FORMAT_ROS2 if bag.is2 else FORMAT_ROS1, "topics": topics}
