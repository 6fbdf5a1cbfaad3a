"""The Rerun entity layout pieces that ``record`` and the viewer importer share.

Both draw skeletons the same way (DESIGN.md "Rerun layout"): one class per source in an
``AnnotationContext`` holding joint names and bones, Points3D of the present joints with
their keypoint ids, ``ViewCoordinates`` from the stream's convention, and the ``frame`` and
``time`` timelines.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.chunk as rrc

from converters.schema import COORDINATES
from converters.skeletons import SkeletonModel

# Session clocks beyond this (ns since 1970: the year 2001) are Unix time (ROS bags).
UNIX_EPOCH_THRESHOLD_NS = 978_307_200 * 10**9


def view_coordinates(convention: str) -> Any:
    """The Rerun ViewCoordinates of a schema coordinate convention (kinect_v2_camera: LUF);
    typed Any because Rerun's constants are typed as the archetype while ``Pinhole`` takes
    them as the component."""
    return getattr(rr.ViewCoordinates, COORDINATES[convention].view)


def skeleton_class(
    class_id: int, label: str, color: tuple[int, int, int], model: SkeletonModel
) -> rr.ClassDescription:
    """An annotation class whose keypoints are the model's joints and connections its bones."""
    return rr.ClassDescription(
        info=rr.AnnotationInfo(id=class_id, label=label, color=color),
        keypoint_annotations=[rr.AnnotationInfo(id=j, label=n) for j, n in enumerate(model.joints)],
        keypoint_connections=list(model.bones),
    )


def time_indexes(frames: np.ndarray | None, t_ns: np.ndarray, start_ns: int) -> list[rr.TimeColumn]:
    """``frame`` (when given) and ``time``: a timestamp for Unix clocks, else a duration from
    ``start_ns``, both to the nanosecond (a duration handed to Rerun in float seconds came
    back 1 ns short for 7 % of the frames of a 30 Hz clock: Rerun multiplies by 1e9 and
    truncates)."""
    if start_ns > UNIX_EPOCH_THRESHOLD_NS:
        time_col = rr.TimeColumn("time", timestamp=t_ns.astype("datetime64[ns]"))
    else:
        time_col = rr.TimeColumn("time", duration=(t_ns - start_ns).astype("timedelta64[ns]"))
    return [time_col] if frames is None else [rr.TimeColumn("frame", sequence=frames), time_col]


def hide_labels(rec: rr.RecordingStream, path: str, radius: float | None = None) -> None:
    """Static style of a skeleton entity: joint names off (they show on hover; 25 labels per
    skeleton make a knot of text), and a radius for every point when given."""
    rec.log(
        path,
        rr.Points3D.from_fields(show_labels=False, radii=None if radius is None else [radius]),
        static=True,
    )


class ListColumn(rr.ComponentColumn):
    """A component column of ``len(offsets) - 1`` rows, row i holding
    ``values[offsets[i]:offsets[i + 1]]`` (``offsets``: an Arrow int32 array), its list array
    built once here. The recorder builds its columns' arrays from numpy directly, without copying
    them: Rerun's component batches (``rrc.ScalarBatch`` and the like) copy every value once
    more and check it, and ``rr.ComponentColumn`` converts its numpy offsets to Arrow at
    every send, which costs a quarter of sending a column (a recording sends a few thousand).
    Only the two methods ``send_columns`` calls are provided."""

    def __init__(self, descriptor: Any, values: pa.Array, offsets: pa.Array) -> None:
        # not ComponentColumn.__init__: it would wrap ``values`` for a partition never made
        self.descriptor = descriptor
        self._rows = pa.ListArray.from_arrays(offsets, values)

    def as_arrow_array(self) -> pa.Array:
        return self._rows


@functools.lru_cache(maxsize=64)
def even_offsets(n_rows: int, per_row: int) -> pa.Array:
    """Arrow int32 ``0, k, 2k, ..., n k``: the offsets of n rows of k values each, made once
    per shape (every scalar column of a chunk has the same)."""
    return pa.array(np.arange(n_rows + 1, dtype=np.int32) * per_row)


def _values(array: np.ndarray, dtype: pa.DataType) -> pa.Array:
    """``array``, flattened, as an Arrow array of ``dtype`` (no copy when it is contiguous and
    of that type already; NaN stays a value, as in Rerun's own batches)."""
    flat = np.ascontiguousarray(array, dtype=dtype.to_pandas_dtype()).reshape(-1)
    return pa.array(flat, type=dtype)


class PresentPoints(NamedTuple):
    """The points of a skeleton stream a Points3D column shows: its present joints, frame by
    frame in row-major order (what ``points[present]`` gives), with the offsets that cut them
    into frames."""

    values: np.ndarray
    """(m, 3) float32 the present points."""
    offsets: np.ndarray
    """(n + 1,) int32: frame i holds points ``offsets[i]:offsets[i + 1]``."""
    joint_ids: np.ndarray
    """(m,) uint16 each point's joint (its keypoint id)."""
    radii: np.ndarray | None
    """(m,) float32 each point's radius, when the stream has them."""


def present_points(
    points: np.ndarray, present: np.ndarray, radii: np.ndarray | None = None
) -> PresentPoints:
    """`PresentPoints` of ``points`` (n, J, 3) where ``present`` (n, J), with ``radii``
    (n, J) when given: the numpy definition (the importer's; the recorder's compiled
    `kinlog.record.derive.compact` equals it bit for bit)."""
    # the present points in row-major order, as points[present] gives them, taken by flat
    # index from a contiguous (n * J, 3): a boolean mask over a strided (n, J, 3) is ten
    # times slower
    flat = np.flatnonzero(present)
    n_rows, n_joints = present.shape
    # row i holds points offsets[i]:offsets[i + 1]: the offsets sum the rows' lengths, so no
    # point can be dropped (partition(lengths) silently drops those beyond a short sum)
    offsets = np.zeros(n_rows + 1, dtype=np.int32)
    np.cumsum(np.count_nonzero(present, axis=1), out=offsets[1:])
    values = np.ascontiguousarray(points).reshape(-1, 3).take(flat, axis=0).astype(np.float32)
    return PresentPoints(
        values,
        offsets,
        joint_ids(n_joints, n_rows).take(flat),  # flat % n_joints, 8x faster
        None if radii is None else np.ascontiguousarray(radii, np.float32).reshape(-1).take(flat),
    )


def points_columns(kept: PresentPoints, class_id: int) -> list[rr.ComponentColumn]:
    """One Points3D row per frame of ``kept``, with keypoint ids, one class and the radii when
    ``kept`` has them, as the columns of one ``send_columns``.

    The columns are what ``rr.Points3D.columns(...).partition(lengths)`` makes (the same
    Arrow types, Position3D float32 triples, KeypointId and ClassId uint16, Radius float32),
    built as Arrow arrays from the frames' offsets directly: that call first cuts every
    component into one-point rows and then cuts them again, which costs more than the
    sending (a recording sends hundreds of these)."""
    offsets = pa.array(kept.offsets)  # once for the three or four columns
    positions = pa.FixedSizeListArray.from_arrays(
        pa.array(kept.values.reshape(-1), type=pa.float32()), type=_POSITION3D
    )
    n_points = len(kept.joint_ids)
    columns: list[rr.ComponentColumn] = [
        ListColumn(_POINTS.descriptor_positions(), positions, offsets),
        ListColumn(_POINTS.descriptor_keypoint_ids(), pa.array(kept.joint_ids, _U16), offsets),
        ListColumn(
            _POINTS.descriptor_class_ids(),
            pa.array(np.full(n_points, class_id, dtype=np.uint16), type=_U16),
            offsets,
        ),
    ]
    if kept.radii is not None:
        columns.append(ListColumn(_POINTS.descriptor_radii(), _values(kept.radii, _F32), offsets))
    return columns


def skeleton_columns(
    points: np.ndarray,
    present: np.ndarray,
    class_id: int,
    radii: np.ndarray | None = None,
) -> list[rr.ComponentColumn]:
    """`points_columns` of the present joints of ``points`` (n, J, 3) (``present`` (n, J)),
    sized by ``radii`` (n, J) when given (the recorder shows a sensor joint's weight that
    way)."""
    return points_columns(present_points(points, present, radii), class_id)


class ChunkBatch:
    """Column sets made into Rerun chunks as they come (`rrc.Chunk.from_columns`, the chunk
    ``send_columns`` makes) and sent together by one ``send_chunks``: measured, 62 + 15 us a
    column set against 109 us for ``send_columns`` each (a recording sends 64 a chunk of
    frames)."""

    def __init__(self) -> None:
        self._chunks: list[rrc.Chunk] = []

    def add(
        self, path: str, indexes: list[rr.TimeColumn], columns: list[rr.ComponentColumn]
    ) -> None:
        self._chunks.append(rrc.Chunk.from_columns(path, indexes, columns))

    def __len__(self) -> int:
        return len(self._chunks)

    def send(self, rec: rr.RecordingStream) -> None:
        """Send what was added, in its order, and start afresh."""
        if self._chunks:
            rec.send_chunks(self._chunks)
            self._chunks = []


_JOINT_IDS: dict[int, np.ndarray] = {}


def joint_ids(n_joints: int, n_rows: int) -> np.ndarray:
    """(n_rows * n_joints,) uint16 ``0, 1, ..., n_joints - 1`` repeated: the joint of each flat
    index of an (n_rows, n_joints) array, kept per skeleton size (read-only) and grown as
    needed; a take from it is what ``flat % n_joints`` gives, without the integer division
    (which cost more than the rest of a skeleton's columns)."""
    ids = _JOINT_IDS.get(n_joints)
    if ids is None or len(ids) < n_rows * n_joints:
        ids = np.tile(np.arange(n_joints, dtype=np.uint16), max(n_rows, 1024))
        ids.flags.writeable = False
        _JOINT_IDS[n_joints] = ids
    return ids[: n_rows * n_joints]


def scalar_columns(values: np.ndarray) -> list[rr.ComponentColumn]:
    """``values`` (n, k) as the Scalars column of n rows of k series each: what
    ``rr.Scalars.columns(scalars=values)`` makes (a list of float64 per row), from an Arrow
    array of the values and the offsets directly, without a copy when ``values`` is a
    contiguous float64 array (a recording sends a few thousand of these; the archetype's own
    path costs twice the sending)."""
    values = np.asarray(values)
    if values.ndim != 2:
        raise ValueError(f"scalars need a (frames, series) array, got shape {values.shape}")
    n, k = values.shape
    return [ListColumn(_SCALARS.descriptor_scalars(), _values(values, _F64), even_offsets(n, k))]


_POINTS, _SCALARS = rr.Points3D, rr.Scalars
_U16, _F32, _F64 = pa.uint16(), pa.float32(), pa.float64()
_POSITION3D = pa.list_(pa.field("item", pa.float32(), nullable=False), 3)
