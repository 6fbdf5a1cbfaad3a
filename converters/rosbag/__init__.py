"""ROS 1 and ROS 2 bags through rosbags: skeletons from tf frames, Azure Kinect bodies, poses.

rosbags' ``AnyReader`` reads ROS 1 ``.bag`` files (uncompressed, bz2 or lz4 chunks) and ROS 2
bags (sqlite3 ``.db3`` or ``.mcap`` storage; the bag directory with ``metadata.yaml`` or the
bare storage file). Three message kinds carry skeletons:

- tf (``tf/tfMessage``, ``tf2_msgs/TFMessage`` on ``/tf``, with ``/tf_static``): every joint
  is a child frame. Transforms are composed up the tree into a fixed frame (default: the
  root of the tree the first skeleton hangs from, with every ``/tf_static`` transform loaded
  first). Joint frames are grouped per body into time steps: openni_tracker and
  kinect2_tracker stamp each joint with its own ``ros::Time::now()``, so one skeleton's
  frames lie microseconds apart; a step collects a body's joint frames until one repeats or a
  stamp is more than ``stamp_tolerance_ms`` (5) past the step's first, and takes the earliest
  stamp. A joint missing from a step is not tracked. Other frames of the chain use their latest
  transform (no interpolation). Built-in names: openni_tracker's ``head_1``, ``left_hand_2``
  and kinect2_tracker's ``<prefix>/user_1/head``, the suffix or ``user_`` number being the
  body id; anything else through a mapping TOML (:func:`load_mapping`).
- ``visualization_msgs/MarkerArray`` (the Azure Kinect ROS driver's ``/body_tracking_data``):
  one marker per joint, ``id = body_id * 100 + k4abt joint index``, the pose in metres in the
  message's frame (``depth_camera_link``, the SDK's depth camera axes).
- ``geometry_msgs/PoseArray``: poses in the joint order a mapping TOML lists (body 0).

Side names: openni_tracker runs NiTE with the depth mirror off (its ``openni_tracker.xml``)
and NiTE names sides for a mirrored image, so its ``left_*`` frames are the person's right
side; the built-in mapping maps them onto the Kinect v2 ``*Right`` joints. kinect2_tracker's
names are taken as the person's own sides. A mapping TOML overrides either.

Timestamps are the header stamp (Unix ns) when set, else the bag's record time:
``timestamp_ns`` = ``device_timestamp_ns`` = that. Coordinates are ``ros_z_up``, except
MarkerArray bodies in the Azure driver's ``*depth_camera_link`` (``azure_depth_camera``).
Messages decode with the ROS 1 Noetic or ROS 2 Humble type store; types it lacks (``tf/
tfMessage`` and ``tf2_msgs/TFMessage`` in ROS 1, any custom type) are registered from the
definitions stored in the bag.

The package splits the job: :mod:`~converters.rosbag.bags` (sniffing, opening),
:mod:`~converters.rosbag.mapping` (mapping TOMLs), :mod:`~converters.rosbag.messages` (tf
skeletons, markers, poses -> rows) and :mod:`~converters.rosbag.reader` (the reader).
"""

from converters.rosbag.bags import (
    AZURE_DEPTH_FRAME,
    AZURE_ID_STRIDE,
    FORMAT_ROS1,
    FORMAT_ROS2,
    MARKER_ARRAY,
    OPTIONS,
    POSE_ARRAY,
    ROS1_MAGIC,
    SQLITE_MAGIC,
    STAMP_TOLERANCE_MS,
    TF_STATIC,
    TF_TYPES,
    bag_topics,
    is_bag,
    is_ros2_directory,
    open_bag,
    sniff_ros1,
    sniff_ros2,
)
from converters.rosbag.mapping import (
    DEFAULT_FRAME_REGEX,
    KINECT2_TRACKER,
    OPENNI_TRACKER,
    FramePattern,
    Mapping,
    builtin_mapping,
    load_mapping,
)
from converters.rosbag.reader import RosbagReader, select_topic

__all__ = [
    "AZURE_DEPTH_FRAME",
    "AZURE_ID_STRIDE",
    "DEFAULT_FRAME_REGEX",
    "FORMAT_ROS1",
    "FORMAT_ROS2",
    "KINECT2_TRACKER",
    "MARKER_ARRAY",
    "OPENNI_TRACKER",
    "OPTIONS",
    "POSE_ARRAY",
    "ROS1_MAGIC",
    "SQLITE_MAGIC",
    "STAMP_TOLERANCE_MS",
    "TF_STATIC",
    "TF_TYPES",
    "FramePattern",
    "Mapping",
    "RosbagReader",
    "bag_topics",
    "builtin_mapping",
    "is_bag",
    "is_ros2_directory",
    "load_mapping",
    "open_bag",
    "select_topic",
    "sniff_ros1",
    "sniff_ros2",
]
