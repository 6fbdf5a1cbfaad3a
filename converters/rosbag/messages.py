"""Message kinds: decoded tf, MarkerArray and PoseArray messages -> skeleton rows."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from converters.base import (
    ConversionReport,
)
from converters.errors import ConversionError
from converters.rosbag.bags import (
    _MARKER_ADD,
    _MAX_TF_DEPTH,
    AZURE_DEPTH_FRAME,
    AZURE_ID_STRIDE,
)
from converters.rosbag.mapping import Mapping
from converters.schema import TRACKED
from converters.skeletons import AZURE_KINECT, SkeletonModel


class _Row(NamedTuple):
    t_ns: int
    body_id: int
    positions: np.ndarray  # (J, 3) float64, NaN where not tracked
    tracking: np.ndarray  # (J,) uint8
    orientations: np.ndarray  # (J, 4) w, x, y, z


class _Kind(Protocol):
    """A message kind: decoded messages in, rows of ``model`` in ``coordinates`` out."""

    model: SkeletonModel
    coordinates: str

    def rows(self, message: Any, bag_ns: int) -> Iterable[_Row]: ...

    def finish(self) -> Iterable[_Row]:
        """Rows still held when the messages end."""
        ...


def _empty_row(t_ns: int, body_id: int, n_joints: int) -> _Row:
    return _Row(
        t_ns,
        body_id,
        np.full((n_joints, 3), np.nan),
        np.zeros(n_joints, np.uint8),
        np.full((n_joints, 4), np.nan),
    )


def _stamp_ns(header: Any, bag_ns: int) -> int:
    """The header stamp in ns, or the bag's record time when the stamp is unset (zero)."""
    stamp = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
    return stamp or bag_ns


# Poses in the tf code are tuples of floats: per-joint numpy calls on 3-vectors cost ~20x more.
Vector = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]  # w, x, y, z
Pose = tuple[Vector, Quaternion]


def _wxyz(q: Any) -> Quaternion:
    """A ROS quaternion (x, y, z, w fields) as kinlog's (w, x, y, z)."""
    return (q.w, q.x, q.y, q.z)


def _quat_mul(a: Quaternion, b: Quaternion) -> Quaternion:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _rotate(q: Quaternion, v: Vector) -> Vector:
    """``v`` rotated by the unit quaternion ``q``: v + w t + u x t with t = 2 u x v."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + y * tz - z * ty,
        vy + w * ty + z * tx - x * tz,
        vz + w * tz + x * ty - y * tx,
    )


def _compose(parent: Pose, link: _Link) -> Pose:
    """The pose of a frame in the fixed frame from its parent's pose and its link."""
    shift = _rotate(parent[1], link.translation)
    origin = parent[0]
    return (
        (origin[0] + shift[0], origin[1] + shift[1], origin[2] + shift[2]),
        _quat_mul(parent[1], link.rotation),
    )


class _Link(NamedTuple):
    parent: str
    translation: Vector
    rotation: Quaternion


_ORIGIN: Pose = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))


def _link(transform: Any) -> tuple[str, _Link]:
    """A TransformStamped as (child frame, link to its parent); leading slashes dropped, as
    tf2 does."""
    t = transform.transform.translation
    return transform.child_frame_id.lstrip("/"), _Link(
        transform.header.frame_id.lstrip("/"),
        (t.x, t.y, t.z),
        _wxyz(transform.transform.rotation),
    )


@dataclass
class _Step:
    """One body's joint frames of one time step, as they arrive."""

    anchor_ns: int  # stamp of the first frame: the tolerance window starts here
    t_ns: int  # earliest stamp: the row's time
    links: dict[str, _Link] = field(default_factory=dict)


class _TfSkeletons:
    """tf messages -> rows: joint frames grouped per body and time step, composed into the
    fixed frame through the tree of every other frame."""

    def __init__(
        self, mapping: Mapping, fixed_frame: str | None, report: ConversionReport, path: Path
    ) -> None:
        self.mapping, self.fixed, self.report, self.path = mapping, fixed_frame, report, path
        self.model = mapping.model
        self.coordinates = "ros_z_up"
        self.tree: dict[str, _Link] = {}
        self.steps: dict[int, _Step] = {}
        self.others: Counter[str] = Counter()  # non-joint child frames, for the error message
        self.matched = False

    def add_static(self, message: Any) -> None:
        """A ``/tf_static`` message: part of the tree, never a joint sample."""
        for transform in message.transforms:
            child, link = _link(transform)
            self.tree[child] = link

    def rows(self, message: Any, bag_ns: int) -> Iterator[_Row]:
        """A ``/tf`` message: joint frames join their body's time step (closing the steps
        they lie beyond), other frames update the tree."""
        for transform in message.transforms:
            child, link = _link(transform)
            hit = self.mapping.match(child)
            if hit is None:
                self.tree[child] = link
                self.others[child] += 1
                continue
            self.matched = True
            stamp = _stamp_ns(transform.header, bag_ns)
            yield from self._close_before(stamp)
            step = self.steps.get(hit[1])
            if step is not None and (
                child in step.links or step.anchor_ns - stamp > self.mapping.tolerance_ns
            ):
                yield from self._close([hit[1]])
                step = None
            if step is None:
                step = self.steps[hit[1]] = _Step(stamp, stamp)
            step.links[child] = link
            step.t_ns = min(step.t_ns, stamp)

    def _close_before(self, stamp: int) -> Iterator[_Row]:
        """Close every body's step that ``stamp`` lies beyond (the tolerance past its first
        frame): frames arrive about in stamp order, so that step is complete. A body that
        vanishes is closed here too, and rows come out in time order."""
        tolerance = self.mapping.tolerance_ns
        yield from self._close(
            [b for b, s in self.steps.items() if stamp - s.anchor_ns > tolerance]
        )

    def finish(self) -> Iterator[_Row]:
        """The open steps; refuses a bag where no frame was a joint."""
        yield from self._close(list(self.steps))
        if not self.matched:
            seen = ", ".join(name for name, _ in self.others.most_common(12)) or "none"
            raise ConversionError(
                self.path,
                f"no tf frame matches the {self.mapping.name}; "
                f"child frames seen: {seen}; give a mapping TOML",
            )

    def _close(self, bodies: list[int]) -> Iterator[_Row]:
        """Rows of these bodies' open steps, in time order."""
        for body in sorted(bodies, key=lambda b: self.steps[b].t_ns):
            yield from self._row(body, self.steps.pop(body))

    def _row(self, body: int, step: _Step) -> Iterator[_Row]:
        if self.fixed is None:
            self.fixed = self._root(next(iter(step.links)), step.links)
            self.report.notes.append(f"tf composed into {self.fixed!r}, the root of the tree")
        row = _empty_row(step.t_ns, body, self.model.n_joints)
        memo: dict[str, Pose | None] = {}
        for frame in step.links:
            pose = self._resolve(frame, step.links, memo, 0)
            if pose is None:
                self.report.dropped[f"joint frame not connected to {self.fixed!r}"] += 1
                continue
            joint = self.mapping.match(frame)[0]  # type: ignore[index]
            row.positions[joint], row.orientations[joint] = pose
            row.tracking[joint] = TRACKED
        if row.tracking.any():
            yield row

    def _parent_link(self, frame: str, links: dict[str, _Link]) -> _Link | None:
        """A joint frame's link comes from its own time step only, any other from the tree."""
        return links.get(frame) if self.mapping.match(frame) else self.tree.get(frame)

    def _resolve(
        self,
        frame: str,
        links: dict[str, _Link],
        memo: dict[str, Pose | None],
        depth: int,
    ) -> Pose | None:
        """Pose (translation, rotation) of ``frame`` in the fixed frame, or None."""
        if frame == self.fixed:
            return _ORIGIN
        if frame not in memo:
            link = self._parent_link(frame, links)
            parent = None
            if link is not None and depth < _MAX_TF_DEPTH:
                parent = self._resolve(link.parent, links, memo, depth + 1)
            memo[frame] = None if parent is None or link is None else _compose(parent, link)
        return memo[frame]

    def _root(self, frame: str, links: dict[str, _Link]) -> str:
        for _ in range(_MAX_TF_DEPTH):
            link = self._parent_link(frame, links)
            if link is None:
                break
            frame = link.parent
        return frame


class _MarkerBodies:
    """MarkerArray messages of the Azure Kinect ROS driver -> one row per body and stamp."""

    def __init__(self, report: ConversionReport, frame_id: str) -> None:
        self.report = report
        self.model = AZURE_KINECT
        self.coordinates = (
            "azure_depth_camera" if frame_id.endswith(AZURE_DEPTH_FRAME) else "ros_z_up"
        )

    def rows(self, message: Any, bag_ns: int) -> Iterator[_Row]:
        bodies: dict[tuple[int, int], _Row] = {}
        for marker in message.markers:
            if marker.action != _MARKER_ADD:
                self.report.dropped["marker action is not ADD"] += 1
                continue
            body, joint = divmod(marker.id, AZURE_ID_STRIDE)
            if marker.id < 0 or joint >= self.model.n_joints:
                self.report.dropped["marker id is no body * 100 + k4abt joint index"] += 1
                continue
            key = (_stamp_ns(marker.header, bag_ns), body)
            row = bodies.get(key) or bodies.setdefault(key, _empty_row(*key, self.model.n_joints))
            p = marker.pose.position
            row.positions[joint] = (p.x, p.y, p.z)
            row.orientations[joint] = _wxyz(marker.pose.orientation)
            row.tracking[joint] = TRACKED
        yield from bodies.values()

    def finish(self) -> Iterable[_Row]:
        return ()


class _PoseJoints:
    """PoseArray messages -> one row each (body 0), poses in the mapping's joint order."""

    def __init__(self, mapping: Mapping, report: ConversionReport) -> None:
        self.order, self.report = mapping.order, report
        self.model = mapping.model
        self.coordinates = "ros_z_up"

    def rows(self, message: Any, bag_ns: int) -> Iterator[_Row]:
        row = _empty_row(_stamp_ns(message.header, bag_ns), 0, self.model.n_joints)
        if len(message.poses) > len(self.order):
            self.report.dropped["pose beyond the mapping's order"] += len(message.poses) - len(
                self.order
            )
        for joint, pose in zip(self.order, message.poses, strict=False):
            if joint is not None:
                p = pose.position
                row.positions[joint] = (p.x, p.y, p.z)
                row.orientations[joint] = _wxyz(pose.orientation)
                row.tracking[joint] = TRACKED
        yield row

    def finish(self) -> Iterable[_Row]:
        return ()
