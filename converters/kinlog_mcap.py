"""kinlog's own MCAP files: the channel layout and schemas, the writer and the reader.

An MCAP written here has the header profile ``kinlog`` (a ROS 2 bag in MCAP storage has
``ros2``: :func:`mcap_profile` tells them apart from the first bytes). Each stream (a session
source or the fused skeleton) gets two channels:

- ``/kinlog/<stream>/skeleton``: one JSON message per row with every column of the common
  schema (``timestamp_ns``, ``frame``, ``body_id``, ``positions``, ``tracking_state``,
  ``orientations`` and ``extra`` when the stream has them) plus the joint names; NaN is
  written as ``null``. The schema record is a JSON Schema (``kinlog.Skeleton``).
- ``/kinlog/<stream>/scene``: a ``foxglove.SceneUpdate`` per row (a sphere per joint, a line
  list of the bones) in one world frame with z up, so Foxglove draws the skeletons upright.

Beside the streams, :meth:`KinlogMcapWriter.write_transforms` writes ``foxglove.FrameTransform``
messages on :data:`TF_TOPIC` (where each sensor's frame sits in the world frame), so
Foxglove's 3D panel can show the sensors' axes and draw anything in their frames.

The stream's Arrow schema (with its kinlog metadata) goes into a ``kinlog.stream`` metadata
record, so the reader restores the exact column types and ``StreamMeta``: a kinlog Arrow
table written here and read back is equal column for column.

Messages are written in the table's row order and read back in file order (not log-time
order), so rows whose timestamps run backwards come back where they were. The message log
time is the row's time on the session clock (``timestamp_ns`` plus the source's clock
offset), clamped at 0 because MCAP times are unsigned; the exact values live in the JSON.
"""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self, Unpack

import numpy as np
import pyarrow as pa
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer

from converters.arrow_file import atomic_path
from converters.base import DEFAULT_BATCH_ROWS, FileReader, ReaderOptions
from converters.errors import ConversionError
from converters.schema import COORDINATES, NOT_TRACKED, StreamMeta, fixed_list_array, kinlog_version

FORMAT = "kinlog_mcap"
PROFILE = "kinlog"
MCAP_MAGIC = b"\x89MCAP0\r\n"
STREAM_RECORD = "kinlog.stream"
SKELETON_SCHEMA = "kinlog.Skeleton"
SCENE_SCHEMA = "foxglove.SceneUpdate"
TRANSFORM_SCHEMA = "foxglove.FrameTransform"
TF_TOPIC = "/kinlog/tf"
SCENE_FRAME = "kinlog_world"
FUSED_STREAM = "fused"

# Drawing: a joint sphere's diameter and a bone's thickness (m); an entity disappears after
# this long without an update, so a lost body does not stay on screen.
_SPHERE_M, _BONE_M, _LIFETIME_NS = 0.05, 0.015, 200_000_000
_PALETTE = [
    (0.12, 0.47, 0.71),
    (1.0, 0.5, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74),
    (0.55, 0.34, 0.29),
]

_NUMBER_OR_NULL = {"type": ["number", "null"]}
SKELETON_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SKELETON_SCHEMA,
    "description": "One row of a kinlog skeleton stream: one body at one frame. Positions in "
    "metres in the stream's coordinate frame, null where a joint is missing.",
    "type": "object",
    "properties": {
        "source": {"type": "string"},
        "frame": {"type": "integer"},
        "timestamp_ns": {"type": "integer"},
        "device_timestamp_ns": {"type": "integer"},
        "body_id": {"type": "integer"},
        "joints": {"type": "array", "items": {"type": "string"}},
        "positions": {
            "type": "array",
            "items": {"type": "array", "items": _NUMBER_OR_NULL, "minItems": 3, "maxItems": 3},
        },
        "tracking_state": {
            "type": "array",
            "items": {"type": "integer", "minimum": 0, "maximum": 2},
        },
        "orientations": {
            "type": "array",
            "items": {"type": "array", "items": _NUMBER_OR_NULL, "minItems": 4, "maxItems": 4},
        },
        "extra": {
            "type": "object",
            "description": "format-specific fields (see the stream's "
            "Arrow schema in its kinlog.stream metadata record)",
        },
    },
    "required": [
        "source",
        "frame",
        "timestamp_ns",
        "device_timestamp_ns",
        "body_id",
        "joints",
        "positions",
        "tracking_state",
    ],
}

_XYZ = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}}
_QUATERNION = {"type": "object", "properties": {a: {"type": "number"} for a in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _XYZ, "orientation": _QUATERNION}}
_COLOR = {"type": "object", "properties": {a: {"type": "number"} for a in "rgba"}}
_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0},
    },
}
_ANY_LIST = {"type": "array"}
SCENE_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCENE_SCHEMA,
    "description": "An update to the entities displayed in a 3D scene (the subset of "
    "Foxglove's SceneUpdate that kinlog writes: spheres and lines)",
    "type": "object",
    "properties": {
        "deletions": _ANY_LIST,
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": _ANY_LIST,
                    "arrows": _ANY_LIST,
                    "cubes": _ANY_LIST,
                    "cylinders": _ANY_LIST,
                    "triangles": _ANY_LIST,
                    "texts": _ANY_LIST,
                    "models": _ANY_LIST,
                    "spheres": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {"pose": _POSE, "size": _XYZ, "color": _COLOR},
                        },
                    },
                    "lines": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {
                                "type": {"type": "integer"},
                                "pose": _POSE,
                                "thickness": {"type": "number"},
                                "scale_invariant": {"type": "boolean"},
                                "points": {"type": "array", "items": _XYZ},
                                "color": _COLOR,
                                "colors": _ANY_LIST,
                                "indices": _ANY_LIST,
                            },
                        },
                    },
                },
            },
        },
    },
}


TRANSFORM_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": TRANSFORM_SCHEMA,
    "description": "A transform between two reference frames in 3D space (Foxglove's "
    "FrameTransform: the pose of the child frame in the parent frame)",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _XYZ,
        "rotation": _QUATERNION,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}


def quaternion_xyzw(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix.

    Shepperd's method: the largest of the four squared components is taken from the
    diagonal and the other three from the off-diagonal sums divided by it, so every component
    keeps float64 precision (square roots of all four lose half the digits of the small
    ones: 1e-8 where the rotation is near a quarter turn)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    squares = (1 + trace, 1 + m[0, 0] - m[1, 1] - m[2, 2], 1 - m[0, 0] + m[1, 1] - m[2, 2],
               1 - m[0, 0] - m[1, 1] + m[2, 2])  # fmt: skip
    k = int(np.argmax(squares))
    r = 2.0 * float(np.sqrt(squares[k]))  # 4 |component k|
    c = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1],  # 4w (x, y, z)
                  m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1]]) / r  # 4 xy, xz, yz
    if k == 0:
        w, x, y, z = r / 4, c[0], c[1], c[2]
    elif k == 1:
        x, w, y, z = r / 4, c[0], c[3], c[4]
    elif k == 2:
        y, w, x, z = r / 4, c[1], c[3], c[5]
    else:
        z, w, x, y = r / 4, c[2], c[4], c[5]
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    norm = float(np.sqrt(x * x + y * y + z * z + w * w))
    return float(x) / norm, float(y) / norm, float(z) / norm, float(w) / norm


def frame_transform(parent: str, child: str, pose: np.ndarray, t_ns: int) -> dict[str, Any]:
    """A ``foxglove.FrameTransform``: ``pose`` (4x4) maps ``child`` coordinates into
    ``parent`` ones (the child frame's pose in the parent)."""
    x, y, z, w = quaternion_xyzw(pose[:3, :3])
    tx, ty, tz = (float(v) for v in pose[:3, 3])
    return {
        "timestamp": _time(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": tx, "y": ty, "z": tz},
        "rotation": {"x": x, "y": y, "z": z, "w": w},
    }


def skeleton_topic(stream: str) -> str:
    """The channel topic of a stream's rows."""
    return f"/kinlog/{stream}/skeleton"


def scene_topic(stream: str) -> str:
    """The channel topic of a stream's Foxglove drawing."""
    return f"/kinlog/{stream}/scene"


def mcap_profile(head: bytes) -> str | None:
    """The profile of an MCAP file from its first bytes (magic, then the Header record:
    opcode 0x01, a uint64 length, a uint32-prefixed profile string); None if not MCAP."""
    start = len(MCAP_MAGIC) + 1 + 8
    if not head.startswith(MCAP_MAGIC) or len(head) < start + 4 or head[len(MCAP_MAGIC)] != 1:
        return None
    (size,) = struct.unpack_from("<I", head, start)
    profile = head[start + 4 : start + 4 + size]
    return profile.decode("utf-8", errors="replace") if len(profile) == size else None


def sniff_bytes(head: bytes) -> bool:
    """True for an MCAP whose profile is kinlog's."""
    return mcap_profile(head) == PROFILE


# --- rows <-> JSON: one codec for every column type the common schema and extras use ---


def _nested_numpy(array: pa.Array) -> np.ndarray:
    """A column of (nested) fixed-size lists or scalars as one numpy array (rows, *sizes)."""
    sizes = []
    values = array
    while pa.types.is_fixed_size_list(values.type):
        sizes.append(values.type.list_size)
        values = values.flatten()  # flatten() honours slice offsets, .values does not
    return np.asarray(values.to_numpy(zero_copy_only=False)).reshape(len(array), *sizes)


def _json_values(array: pa.Array) -> list[Any]:
    """One JSON-ready value per row of ``array``: lists for fixed-size lists, dicts for
    structs, strings for dictionary-encoded columns, ``None`` for NaN."""
    if pa.types.is_struct(array.type):
        children = {
            f.name: _json_values(c) for f, c in zip(array.type, array.flatten(), strict=True)
        }
        return [
            dict(zip(children, row, strict=True)) for row in zip(*children.values(), strict=True)
        ]
    if pa.types.is_dictionary(array.type):
        return list(array.dictionary_decode().to_pylist())
    values = _nested_numpy(array)
    if values.dtype.kind != "f":
        return list(values.tolist())
    wide = values.astype(np.float64)  # exact for float32: its repr reads back to the same float
    out = wide.astype(object)
    out[np.isnan(wide)] = None
    return list(out.tolist())


def _arrow_values(values: list[Any], dtype: pa.DataType) -> pa.Array:
    """Inverse of :func:`_json_values` for a column of type ``dtype``."""
    if pa.types.is_struct(dtype):
        children = [_arrow_values([v[f.name] for v in values], f.type) for f in dtype]
        return pa.StructArray.from_arrays(children, fields=list(dtype))
    if pa.types.is_dictionary(dtype):
        return pa.array(values, dtype.value_type).dictionary_encode().cast(dtype)
    leaf = dtype
    while pa.types.is_fixed_size_list(leaf):
        leaf = leaf.value_type
    array = np.array(values, dtype=leaf.to_pandas_dtype())  # None -> NaN for floats
    if pa.types.is_fixed_size_list(dtype):
        return fixed_list_array(array, dtype)
    return pa.array(array, type=dtype)


def encode_rows(batch: pa.RecordBatch, joints: list[str]) -> list[dict[str, Any]]:
    """The JSON message of every row of ``batch`` (every column, and the joint names)."""
    columns = {name: _json_values(batch.column(name)) for name in batch.schema.names}
    rows = [dict(zip(columns, row, strict=True)) for row in zip(*columns.values(), strict=True)]
    for row in rows:
        row["joints"] = joints
    return rows


def decode_rows(rows: list[dict[str, Any]], schema: pa.Schema) -> pa.RecordBatch:
    """A record batch in ``schema`` from decoded JSON messages."""
    columns = [_arrow_values([row[f.name] for row in rows], f.type) for f in schema]
    return pa.RecordBatch.from_arrays(columns, schema=schema)


# --- drawing ---


_AXES = {
    "forward": (1, 0, 0),
    "back": (-1, 0, 0),
    "left": (0, 1, 0),
    "right": (0, -1, 0),
    "up": (0, 0, 1),
    "down": (0, 0, -1),
}


def z_up(coordinates: str) -> np.ndarray:
    """3x3 rotation from a kinlog coordinate convention to a z-up frame (x forward, y left),
    the frame Foxglove's 3D panel expects: each column is where that axis points."""
    conv = COORDINATES[coordinates]
    return np.array([_AXES[conv.x], _AXES[conv.y], _AXES[conv.z]], dtype=np.float64).T


def _xyz(p: np.ndarray) -> dict[str, float]:
    """A drawing's point, to the micrometre: short JSON, far finer than any viewer shows."""
    return {"x": round(float(p[0]), 6), "y": round(float(p[1]), 6), "z": round(float(p[2]), 6)}


def _time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


_IDENTITY_POSE = {
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
}


def scene_update(
    entity: str,
    t_ns: int,
    points: np.ndarray,
    shown: np.ndarray,
    bones: tuple[tuple[int, int], ...],
    rgb: tuple[float, ...],
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` drawing one skeleton: ``points`` (J, 3) in the scene frame,
    ``shown`` (J,) which joints to draw, bones as joint index pairs."""
    color = {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": 1.0}
    size = {"x": _SPHERE_M, "y": _SPHERE_M, "z": _SPHERE_M}
    spheres = [
        {
            "pose": {"position": _xyz(p), "orientation": _IDENTITY_POSE["orientation"]},
            "size": size,
            "color": color,
        }
        for p in points[shown]
    ]
    ends = [_xyz(points[j]) for a, b in bones if shown[a] and shown[b] for j in (a, b)]
    line_list = {
        "type": 2,
        "pose": _IDENTITY_POSE,
        "thickness": _BONE_M,
        "scale_invariant": False,
        "points": ends,
        "color": color,
        "colors": [],
        "indices": [],
    }
    lines = [line_list] if ends else []
    return {
        "deletions": [],
        "entities": [
            {
                "timestamp": _time(t_ns),
                "frame_id": SCENE_FRAME,
                "id": entity,
                "lifetime": _time(_LIFETIME_NS),
                "frame_locked": False,
                "metadata": [],
                "arrows": [],
                "cubes": [],
                "spheres": spheres,
                "cylinders": [],
                "lines": lines,
                "triangles": [],
                "texts": [],
                "models": [],
            }
        ],
    }


# --- writer ---


@dataclass(frozen=True)
class McapStream:
    """A stream being written: its channels, joints and how its rows map to the scene."""

    name: str
    meta: StreamMeta
    skeleton_channel: int
    scene_channel: int
    to_scene: np.ndarray  # 4x4: stream frame -> scene frame (z up)
    clock_offset_ns: int
    color: tuple[float, ...]


class KinlogMcapWriter:
    """Writes kinlog streams into an MCAP file (atomically: the file appears when the block
    ends without error). Add a stream, write its batches, then the next stream."""

    def __init__(self, path: str | Path, info: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.info = info or {}
        self._stack = ExitStack()
        self._streams = 0
        self.messages = 0

    def __enter__(self) -> Self:
        try:
            tmp = self._stack.enter_context(atomic_path(self.path))
            self._mcap = Writer(self._stack.enter_context(open(tmp, "wb")))
            self._mcap.start(profile=PROFILE, library=f"kinlog {kinlog_version()}")
            self._schemas = {
                name: self._mcap.register_schema(name, "jsonschema", json.dumps(doc).encode())
                for name, doc in (
                    (SKELETON_SCHEMA, SKELETON_JSON_SCHEMA),
                    (SCENE_SCHEMA, SCENE_JSON_SCHEMA),
                    (TRANSFORM_SCHEMA, TRANSFORM_JSON_SCHEMA),
                )
            }
            self._tf_channel: int | None = None
            self._mcap.add_metadata("kinlog", {"kinlog_version": kinlog_version(), **self.info})
        except OSError as err:
            self._stack.close()
            raise ConversionError(self.path, f"cannot write: {err.strerror or err}") from err
        return self

    def add_stream(
        self,
        name: str,
        schema: pa.Schema,
        to_world: np.ndarray | None = None,
        world_coordinates: str | None = None,
        clock_offset_ns: int = 0,
    ) -> McapStream:
        """Register a stream: its schema record and channels. ``to_world`` (4x4) maps the
        stream's frame into a common world whose convention is ``world_coordinates`` (default:
        the stream's own frame and convention); ``clock_offset_ns`` puts it on the session
        clock for the message log times."""
        meta = StreamMeta.from_schema(schema, self.path)
        encoded = base64.b64encode(schema.serialize().to_pybytes()).decode()
        self._mcap.add_metadata(
            STREAM_RECORD, {"stream": name, "topic": skeleton_topic(name), "arrow_schema": encoded}
        )
        to_scene = np.eye(4)
        to_scene[:3, :3] = z_up(world_coordinates or meta.coordinates)
        if to_world is not None:
            to_scene = to_scene @ to_world
        channels = [
            self._mcap.register_channel(topic, "json", self._schemas[schema_name])
            for topic, schema_name in (
                (skeleton_topic(name), SKELETON_SCHEMA),
                (scene_topic(name), SCENE_SCHEMA),
            )
        ]
        self._streams += 1
        return McapStream(
            name,
            meta,
            channels[0],
            channels[1],
            to_scene,
            clock_offset_ns,
            _PALETTE[(self._streams - 1) % len(_PALETTE)],
        )

    def write_transforms(self, transforms: list[tuple[str, str, np.ndarray]], t_ns: int) -> None:
        """Write ``foxglove.FrameTransform`` messages on :data:`TF_TOPIC` at ``t_ns``: one per
        (parent frame, child frame, 4x4 child -> parent). Foxglove holds a transform until a
        newer one, so fixed sensors need one message each at the start."""
        if self._tf_channel is None:
            self._tf_channel = self._mcap.register_channel(
                TF_TOPIC, "json", self._schemas[TRANSFORM_SCHEMA]
            )
        t_ns = max(int(t_ns), 0)
        for parent, child, pose in transforms:
            doc = frame_transform(parent, child, pose, t_ns)
            self._mcap.add_message(
                self._tf_channel,
                log_time=t_ns,
                publish_time=t_ns,
                data=json.dumps(doc, separators=(",", ":")).encode(),
                sequence=self.messages % 2**32,
            )
            self.messages += 1

    def write(self, stream: McapStream, batch: pa.RecordBatch) -> None:
        """Write every row of ``batch``: its skeleton message and its scene update."""
        model = stream.meta.skeleton
        rows = encode_rows(batch, list(model.joints))
        log_ns = np.maximum(batch.column("timestamp_ns").to_numpy() + stream.clock_offset_ns, 0)
        tracking = _nested_numpy(batch.column("tracking_state"))
        local = _nested_numpy(batch.column("positions")).astype(np.float64)
        scene = local @ stream.to_scene[:3, :3].T + stream.to_scene[:3, 3]
        shown = (tracking > NOT_TRACKED) & np.isfinite(scene).all(axis=2)
        for i, row in enumerate(rows):
            t_ns = int(log_ns[i])
            entity = f"{stream.name}/{row['body_id']}"
            drawing = scene_update(entity, t_ns, scene[i], shown[i], model.bones, stream.color)
            for channel, doc in ((stream.skeleton_channel, row), (stream.scene_channel, drawing)):
                self._mcap.add_message(
                    channel,
                    log_time=t_ns,
                    publish_time=t_ns,
                    data=json.dumps(doc, separators=(",", ":")).encode(),
                    sequence=self.messages % 2**32,
                )
                self.messages += 1

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc is None:
                self._mcap.finish()  # type: ignore[no-untyped-call]
        finally:
            self._stack.__exit__(exc_type, exc, tb)


# --- reader ---

# What a damaged MCAP raises from the mcap package and the stdlib decoders under it.
_MCAP_ERRORS = (McapError, struct.error, EOFError, ValueError, KeyError, TypeError, OSError,
                OverflowError, MemoryError, IndexError, RuntimeError)  # fmt: skip
"""What a damaged MCAP raised in the fuzz campaign; zstd and lz4 errors have no common base
and reach :meth:`FileReader.batches`'s net, which names the message too."""
# Rows per batch: decoded JSON rows are Python objects (~5 KB a 25-joint row), so batches are
# a quarter of the converters' default to keep the working set near theirs.
MCAP_BATCH_ROWS = DEFAULT_BATCH_ROWS // 4


class KinlogMcapReader(FileReader):
    """Reads one stream of a kinlog MCAP back into the common schema, a batch at a time.

    ``topic`` picks the stream (its skeleton topic or its name); by default the only stream,
    or the fused one when there are several.
    """

    def __init__(
        self,
        path: str | Path,
        source: str | None = None,
        topic: str | None = None,
        batch_rows: int = MCAP_BATCH_ROWS,
        **options: Unpack[ReaderOptions],
    ) -> None:
        super().__init__(path, source, batch_rows, **options)
        self.source = source  # type: ignore[assignment]  # rows keep their stored source
        self.requested = topic
        self._done = 0
        self._total = 1
        self._file: IO[bytes] | None = None

    empty_ok = True  # an empty stream is a valid kinlog export

    def _enter(self) -> None:
        try:
            self._file = open(self.path, "rb")  # noqa: SIM115 (closed by close())
        except OSError as err:
            raise ConversionError(self.path, f"cannot read: {err.strerror}") from err
        self._open()

    def where(self) -> str:
        """The message being decoded."""
        return f"message {self._done} of {getattr(self, 'topic', 'the file')}"

    def _open(self) -> None:
        assert self._file is not None
        try:
            mcap = make_reader(self._file)
            profile = mcap.get_header().profile
            streams = {
                r.metadata["topic"]: r.metadata
                for r in mcap.iter_metadata()
                if r.name == STREAM_RECORD
            }
            summary = mcap.get_summary()
        except _MCAP_ERRORS as err:
            raise ConversionError(
                self.path, f"not a readable MCAP file (truncated or damaged?): {err}", "summary"
            ) from err
        if summary is None:
            raise ConversionError(self.path, "no summary section (truncated?)", "summary")
        if profile != PROFILE:
            raise ConversionError(
                self.path, f"MCAP profile {profile!r} is not kinlog's ({PROFILE!r})", "header"
            )
        self.topic = self._choose(streams)
        raw = base64.b64decode(streams[self.topic]["arrow_schema"])
        self.schema = pa.ipc.read_schema(pa.py_buffer(raw))
        self.meta = StreamMeta.from_schema(self.schema, self.path)
        self._channels = {c.id for c in summary.channels.values() if c.topic == self.topic}
        self._chunks = sorted(
            (c for c in summary.chunk_indexes if self._channels & c.message_index_offsets.keys()),
            key=lambda c: c.chunk_start_offset,
        )
        if summary.statistics is not None:
            counts = summary.statistics.channel_message_counts
            self._total = max(sum(counts.get(i, 0) for i in self._channels), 1)

    def _choose(self, streams: dict[str, dict[str, str]]) -> str:
        if self.requested is not None:
            for topic, record in streams.items():
                if self.requested in (topic, record["stream"]):
                    return topic
            raise ConversionError(
                self.path,
                f"no stream {self.requested!r}; streams: {', '.join(sorted(streams)) or 'none'}",
            )
        if len(streams) == 1:
            return next(iter(streams))
        if skeleton_topic(FUSED_STREAM) in streams:
            return skeleton_topic(FUSED_STREAM)
        raise ConversionError(
            self.path,
            "several streams and none is the fused one; pass "
            f"topic (one of {', '.join(sorted(streams)) or 'none'})",
        )

    def close(self) -> None:
        """Close the file; safe to call twice."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def position(self) -> int:
        """Bytes consumed, estimated from the share of the stream's messages read."""
        return self.path.stat().st_size * min(self._done, self._total) // self._total

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """The stream's rows in file order, ``batch_rows`` at a time."""
        rows: list[dict[str, Any]] = []
        for row in self._rows():
            rows.append(row)
            if len(rows) >= self.batch_rows:
                yield self._batch(rows)
                rows = []
        if rows:
            yield self._batch(rows)

    def _rows(self) -> Iterator[dict[str, Any]]:
        """The stream's messages in file order, one chunk in memory at a time (the mcap
        package's file-order iteration reads every chunk before yielding a message)."""
        assert self._file is not None
        for chunk in self._chunks:
            try:
                self._file.seek(chunk.chunk_start_offset + 1 + 8)  # past opcode and length
                records = breakup_chunk(Chunk.read(ReadDataStream(self._file)))
            except _MCAP_ERRORS as err:
                where = f"chunk at byte {chunk.chunk_start_offset}"
                raise ConversionError(self.path, f"damaged MCAP: {err}", where) from err
            for record in records:
                if isinstance(record, Message) and record.channel_id in self._channels:
                    try:
                        row = json.loads(record.data)
                    except ValueError as err:
                        where = f"message {self._done + 1} of {self.topic}"
                        raise ConversionError(self.path, f"damaged MCAP: {err}", where) from err
                    self._done += 1
                    yield row

    def _batch(self, rows: list[dict[str, Any]]) -> pa.RecordBatch:
        try:
            batch = decode_rows(rows, self.schema)
        except (KeyError, TypeError, ValueError, OverflowError, pa.ArrowInvalid) as err:
            where = f"near message {self._done} of {self.topic}"
            raise ConversionError(
                self.path, f"message does not match the stream's schema: {err!r}", where
            ) from err
        self.report.records += len(rows)
        self.report.rows += len(rows)
        return batch
