"""The Rerun entity layout pieces that ``record`` and the viewer importer share.

Both draw skeletons the same way (DESIGN.md "Rerun layout"): one class per source in an
``AnnotationContext`` holding joint names and bones, Points3D of the present joints with
their keypoint ids, ``ViewCoordinates`` from the stream's convention, and the ``frame`` and
``time`` timelines.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import rerun as rr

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
    ``start_ns``."""
    if start_ns > UNIX_EPOCH_THRESHOLD_NS:
        time_col = rr.TimeColumn("time", timestamp=t_ns.astype("datetime64[ns]"))
    else:
        time_col = rr.TimeColumn("time", duration=(t_ns - start_ns) / 1e9)
    return [time_col] if frames is None else [rr.TimeColumn("frame", sequence=frames), time_col]


def hide_labels(rec: rr.RecordingStream, path: str, radius: float | None = None) -> None:
    """Static style of a skeleton entity: joint names off (they show on hover; 25 labels per
    skeleton make a knot of text), and a radius for every point when given."""
    rec.log(
        path,
        rr.Points3D.from_fields(show_labels=False, radii=None if radius is None else [radius]),
        static=True,
    )


def send_skeleton(
    rec: rr.RecordingStream,
    path: str,
    indexes: list[rr.TimeColumn],
    points: np.ndarray,
    present: np.ndarray,
    class_id: int,
    radii: np.ndarray | None = None,
) -> None:
    """One Points3D row per frame with the present joints only (points (n, J, 3), present
    (n, J)), keypoint ids and one class, sent as columns; ``radii`` (n, J), when given, sizes
    each point (the recorder shows a sensor joint's weight that way)."""
    lengths = present.sum(axis=1)
    keypoints = np.nonzero(present)[1]
    columns = rr.Points3D.columns(
        positions=points[present],
        keypoint_ids=keypoints,
        class_ids=np.full(len(keypoints), class_id),
        radii=None if radii is None else radii[present],
    ).partition(lengths)
    # partition() silently drops points when the lengths sum short (DESIGN.md): check it.
    if int(lengths.sum()) != len(keypoints):
        raise AssertionError(
            f"{path}: partition lengths sum to {lengths.sum()}, {len(keypoints)} points"
        )
    rec.send_columns(path, indexes=indexes, columns=columns)
