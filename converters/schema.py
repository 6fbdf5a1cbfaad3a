"""The common Arrow schema every converter writes: the contract between the parts of kinlog.

One row per (source, frame, body). Joints are fixed-size lists, so a batch turns into a numpy
array ``(rows, joints, 3)`` without copying (:func:`positions_array`). What a format carries
beyond that goes in an optional ``extra`` struct column, so nothing in a file is lost.

Schema metadata (JSON under the ``kinlog`` key) records the schema version, the skeleton
model with joint names and bones, units, the coordinate convention, where the data came
from (format, file, sha256) and which converter and kinlog version wrote it. Readers call
:func:`StreamMeta.from_schema`, which refuses versions and layouts it does not understand.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import pyarrow as pa

from converters.errors import ConversionError
from converters.skeletons import SkeletonModel, model_from_names

SCHEMA_VERSION = 1
METADATA_KEY = b"kinlog"

# Tracking states (Kinect SDK semantics; mocap uses TRACKED for present, NOT_TRACKED missing).
NOT_TRACKED, INFERRED, TRACKED = 0, 1, 2


@dataclass(frozen=True)
class Coordinates:
    """A sensor frame's axis convention; all are right-handed, in metres.

    ``view`` is the three-letter Rerun ``ViewCoordinates`` name (x, y, z directions), so a
    viewer shows the skeleton upright.
    """

    name: str
    x: str
    y: str
    z: str
    view: str


COORDINATES: dict[str, Coordinates] = {
    c.name: c
    for c in (
        # Kinect v2 camera space: origin at the IR sensor, x to the sensor's left, y up, z out.
        Coordinates("kinect_v2_camera", "left", "up", "forward", "LUF"),
        # Azure Kinect depth camera: x right, y down, z forward (the OpenCV camera frame).
        Coordinates("azure_depth_camera", "right", "down", "forward", "RDF"),
        Coordinates("motive_y_up", "right", "up", "back", "RUB"),
        Coordinates("ros_z_up", "forward", "left", "up", "FLU"),
        # BVH files, and kinlog's simulated world: y up, the figure facing +z (so x is to its
        # left), shown from the front (x to the viewer's right, z towards the viewer).
        Coordinates("bvh_y_up", "right", "up", "back", "RUB"),
        # A lab frame with z up (Vicon/C3D convention); x and y are the lab's own axes.
        Coordinates("lab_z_up", "forward", "left", "up", "FLU"),
    )
}


def kinlog_version() -> str:
    """The installed kinlog distribution's version, recorded in every file written."""
    try:
        return importlib_metadata.version("kinlog")
    except importlib_metadata.PackageNotFoundError:
        return "0+unknown"


@dataclass(frozen=True)
class StreamMeta:
    """What a skeleton stream's schema metadata says about it."""

    skeleton: SkeletonModel
    coordinates: str
    source_format: str
    source_file: str
    source_sha256: str
    converter: str
    rate_hz: float | None = None
    units: str = "m"
    schema_version: int = SCHEMA_VERSION
    kinlog_version: str = ""

    def to_json(self) -> str:
        """The metadata document stored under the ``kinlog`` key."""
        doc = {k: v for k, v in asdict(self).items() if k != "skeleton"}
        doc["kinlog_version"] = self.kinlog_version or kinlog_version()
        doc["skeleton"] = {
            "name": self.skeleton.name,
            "joints": list(self.skeleton.joints),
            "bones": [list(b) for b in self.skeleton.bone_names()],
        }
        return json.dumps(doc)

    @classmethod
    def from_schema(cls, schema: pa.Schema, path: str | Path | None = None) -> StreamMeta:
        """Read and validate the metadata of a kinlog stream; refuse what is not one."""
        raw = (schema.metadata or {}).get(METADATA_KEY)
        if raw is None:
            raise ConversionError(path, "not a kinlog skeleton stream (no 'kinlog' metadata)")
        try:
            doc = json.loads(raw)
            version = int(doc["schema_version"])
            if version != SCHEMA_VERSION:
                raise ConversionError(
                    path,
                    f"schema version {version} is not supported by this kinlog "
                    f"(it reads version {SCHEMA_VERSION}); convert the input again",
                )
            sk = doc["skeleton"]
            _check_skeleton(sk, path)
            skeleton = model_from_names(sk["name"], sk["joints"], [tuple(b) for b in sk["bones"]])
            meta = cls(
                skeleton=skeleton,
                coordinates=doc["coordinates"],
                source_format=doc["source_format"],
                source_file=doc["source_file"],
                source_sha256=doc["source_sha256"],
                converter=doc["converter"],
                rate_hz=doc.get("rate_hz"),
                units=doc["units"],
                schema_version=version,
                kinlog_version=doc["kinlog_version"],
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ConversionError(path, f"malformed kinlog metadata: {err!r}") from err
        if meta.units != "m" or meta.coordinates not in COORDINATES:
            raise ConversionError(
                path, f"unsupported units {meta.units!r} or coordinates {meta.coordinates!r}"
            )
        _check_layout(schema, skeleton.n_joints, path)
        return meta


def _check_skeleton(sk: object, path: str | Path | None) -> None:
    """Refuse skeleton metadata whose joints are not unique strings or whose bones name
    joints it does not have (both would mislabel every joint downstream)."""
    if not isinstance(sk, dict) or not isinstance(sk.get("name"), str):
        raise ConversionError(path, "malformed kinlog metadata: skeleton lacks a name")
    joints, bones = sk.get("joints"), sk.get("bones")
    if not isinstance(joints, list) or not joints or not all(isinstance(j, str) for j in joints):
        raise ConversionError(path, "malformed kinlog metadata: joints are not a list of names")
    if len(set(joints)) != len(joints):
        dup = next(j for j in joints if joints.count(j) > 1)
        raise ConversionError(path, f"malformed kinlog metadata: joint {dup!r} appears twice")
    if not isinstance(bones, list):
        raise ConversionError(path, "malformed kinlog metadata: bones are not a list")
    known = set(joints)
    for bone in bones:
        if not (isinstance(bone, list) and len(bone) == 2 and all(b in known for b in bone)):
            raise ConversionError(
                path, f"malformed kinlog metadata: bone {bone!r} is not a pair of its joints"
            )


def _joint_list(value_type: pa.DataType, n_joints: int) -> pa.DataType:
    return pa.list_(pa.field("joint", value_type, nullable=False), n_joints)


def _vector(n: int) -> pa.DataType:
    return pa.list_(pa.field("axis", pa.float32(), nullable=False), n)


def _columns(n_joints: int, orientations: bool) -> list[pa.Field]:
    """The contract's columns for a skeleton of ``n_joints`` (``extra`` is per format)."""
    fields = [
        pa.field("source", pa.dictionary(pa.int32(), pa.string()), nullable=False),
        pa.field("frame", pa.int64(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("device_timestamp_ns", pa.int64(), nullable=False),
        pa.field("body_id", pa.int64(), nullable=False),
        pa.field("positions", _joint_list(_vector(3), n_joints), nullable=False),
        pa.field("tracking_state", _joint_list(pa.uint8(), n_joints), nullable=False),
    ]
    if orientations:
        fields.append(pa.field("orientations", _joint_list(_vector(4), n_joints), nullable=False))
    return fields


def make_schema(
    meta: StreamMeta, *, orientations: bool = False, extra: pa.StructType | None = None
) -> pa.Schema:
    """The Arrow schema of a stream of ``meta.skeleton``; metadata attached."""
    fields = _columns(meta.skeleton.n_joints, orientations)
    if extra is not None:
        fields.append(pa.field("extra", extra, nullable=False))
    return pa.schema(fields, metadata={METADATA_KEY: meta.to_json().encode()})


def _check_layout(schema: pa.Schema, n_joints: int, path: str | Path | None) -> None:
    """Refuse a schema whose columns do not match the contract (names, types, joint count)."""
    for field in _columns(n_joints, "orientations" in schema.names):
        if field.name not in schema.names:
            raise ConversionError(path, f"kinlog stream lacks the column {field.name!r}")
        actual = schema.field(field.name).type
        if not actual.equals(field.type):
            raise ConversionError(path, f"column {field.name!r} is {actual}, expected {field.type}")


def fixed_list_array(values: np.ndarray, list_type: pa.DataType) -> pa.Array:
    """Nest a numpy array into (nested) fixed-size lists of exactly ``list_type``.

    The innermost value type decides the dtype; the array's trailing dimensions must match
    the list sizes. One copy at most (when ``values`` is not already contiguous).
    """
    chain = []
    inner = list_type
    while isinstance(inner, pa.FixedSizeListType):
        chain.append(inner)
        inner = inner.value_type
    # A float64 beyond float32 becomes inf here, silently: the bounds check that every
    # reader applies to its batches then sets that joint not tracked and counts it.
    with np.errstate(over="ignore", invalid="ignore"):
        flat = np.ascontiguousarray(values, dtype=inner.to_pandas_dtype()).reshape(-1)
    arr: pa.Array = pa.array(flat, type=inner)
    for level in reversed(chain):
        arr = pa.FixedSizeListArray.from_arrays(arr, type=level)
    return arr


def build_batch(
    schema: pa.Schema,
    source: str,
    frame: np.ndarray,
    device_timestamp_ns: np.ndarray,
    body_id: np.ndarray,
    positions: np.ndarray,
    tracking_state: np.ndarray,
    orientations: np.ndarray | None = None,
    extra: pa.StructArray | None = None,
) -> pa.RecordBatch:
    """A record batch in ``schema`` from numpy columns.

    ``timestamp_ns`` starts equal to the device clock: converters never shift time, sessions
    add the manifest's clock offset once at sync.
    """
    rows = len(frame)
    source_col = pa.DictionaryArray.from_arrays(
        pa.array(np.zeros(rows, dtype=np.int32)), pa.array([source])
    )
    ts = pa.array(np.asarray(device_timestamp_ns, dtype=np.int64))
    columns = [
        source_col,
        pa.array(np.asarray(frame, dtype=np.int64)),
        ts,
        ts,
        pa.array(np.asarray(body_id, dtype=np.int64)),
        fixed_list_array(positions, schema.field("positions").type),
        fixed_list_array(tracking_state, schema.field("tracking_state").type),
    ]
    if "orientations" in schema.names:
        if orientations is None:
            orientations = np.full((rows, positions.shape[1], 4), np.nan, dtype=np.float32)
        columns.append(fixed_list_array(orientations, schema.field("orientations").type))
    if "extra" in schema.names:
        columns.append(extra)
    return pa.RecordBatch.from_arrays(columns, schema=schema)


def positions_array(data: pa.RecordBatch | pa.Table) -> np.ndarray:
    """``positions`` as a read-only float32 view ``(rows, J, 3)``, without copying."""
    return _joint_values(data, "positions", 3)


def tracking_array(data: pa.RecordBatch | pa.Table) -> np.ndarray:
    """``tracking_state`` as a read-only uint8 view ``(rows, J)``, without copying."""
    return _joint_values(data, "tracking_state", 0)


def orientations_array(data: pa.RecordBatch | pa.Table) -> np.ndarray:
    """``orientations`` (w, x, y, z per joint) as a read-only float32 view ``(rows, J, 4)``."""
    return _joint_values(data, "orientations", 4)


def _joint_values(data: pa.RecordBatch | pa.Table, name: str, width: int) -> np.ndarray:
    col = data.column(name)
    chunks = col.chunks if isinstance(col, pa.ChunkedArray) else [col]
    n_joints = col.type.list_size
    views = []
    for chunk in chunks:
        values = chunk.flatten()
        if width:
            values = values.flatten()
        arr = values.to_numpy(zero_copy_only=True)
        views.append(
            arr.reshape((len(chunk), n_joints, width) if width else (len(chunk), n_joints))
        )
    if len(views) == 1:
        return np.asarray(views[0])
    if not views:
        return np.empty((0, n_joints, width) if width else (0, n_joints))
    return np.concatenate(views)  # a multi-chunk table cannot be one view; one copy here


def take_rows(table: pa.Table, rows: np.ndarray) -> pa.Table:
    """``table.take(rows)``, taken chunk by chunk.

    Arrow concatenates a chunked column before a take, so ``Table.take`` of a few rows of a
    long multi-batch stream copies the whole column first (measured: 22 MB of allocation for
    500 rows of a 10-minute mocap). Taking from each record batch only the rows it holds
    keeps a take as small as its result.
    """
    rows = np.asarray(rows, dtype=np.int64)
    batches = table.to_batches()
    if len(batches) <= 1 or len(rows) == 0:
        return table.take(pa.array(rows))
    starts = np.cumsum([0] + [b.num_rows for b in batches])
    which = np.searchsorted(starts, rows, side="right") - 1
    order = np.argsort(which, kind="stable")
    pieces = []
    for b in np.unique(which):
        local = rows[order][which[order] == b] - starts[b]
        pieces.append(pa.Table.from_batches([batches[b].take(pa.array(local))]))
    taken = pa.concat_tables(pieces).combine_chunks()
    if np.all(order[:-1] < order[1:]):  # already in file order: no reordering needed
        return taken
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    return taken.take(pa.array(inverse))
