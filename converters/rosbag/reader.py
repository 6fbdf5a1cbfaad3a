"""The reader: one skeleton topic of a bag into the common schema."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Unpack

import numpy as np
import pyarrow as pa
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, TopicInfo
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from converters.base import (
    DEFAULT_BATCH_ROWS,
    FileReader,
    ReaderOptions,
    describe_file,
    file_sha256,
)
from converters.errors import ConversionError
from converters.rosbag.bags import (
    _KINDS,
    FORMAT_ROS1,
    FORMAT_ROS2,
    STAMP_TOLERANCE_MS,
    TF_STATIC,
    TF_TYPES,
    open_bag,
)
from converters.rosbag.mapping import Mapping, builtin_mapping, load_mapping
from converters.rosbag.messages import _Kind, _MarkerBodies, _PoseJoints, _Row, _TfSkeletons
from converters.schema import build_batch, make_schema


def _typestore(bag: AnyReader, msgtypes: set[str], path: Path) -> Typestore:
    """The distribution's default store plus every type the bag defines that it lacks."""
    store = get_typestore(Stores.ROS2_HUMBLE if bag.is2 else Stores.ROS1_NOETIC)
    store.register(
        {
            name: fields
            for name, fields in bag.typestore.fielddefs.items()
            if name not in store.fielddefs
        }
    )
    if missing := sorted(msgtypes - set(store.fielddefs)):
        distro = "ROS 2 Humble" if bag.is2 else "ROS 1 Noetic"
        raise ConversionError(
            path,
            f"message type {missing[0]} is neither in the {distro} type "
            "store nor defined in the bag",
        )
    return store


def _bag_sha256(path: Path) -> str:
    """sha256 of a bag file, or of a bag directory's files (names and contents, by name)."""
    if not path.is_dir():
        return file_sha256(path)
    digest = hashlib.sha256()
    for item in sorted(p for p in path.iterdir() if p.is_file()):
        digest.update(f"{item.name}\0{file_sha256(item)}\n".encode())
    return digest.hexdigest()


def _describe(topics: dict[str, TopicInfo]) -> str:
    return (
        ", ".join(
            f"{n} ({t.msgtype or 'several types'}, {t.msgcount})" for n, t in sorted(topics.items())
        )
        or "none"
    )


def select_topic(
    topics: dict[str, TopicInfo], topic: str | None, mapping: Mapping | None, path: Path
) -> tuple[str, str]:
    """(topic, kind) to convert: ``topic`` if given; else the kind the mapping is for
    (``order``: PoseArray, ``[joints]``: tf), then a MarkerArray topic, tf, PoseArray (a kind
    that does not fit the mapping is refused when the reader sets it up, with the reason)."""
    if topic is not None:
        info = topics.get(topic)
        kind = _KINDS.get(info.msgtype or "") if info else None
        if kind is None or topic == TF_STATIC:
            raise ConversionError(
                path,
                f"topic {topic!r} is not a skeleton topic (tf, "
                f"MarkerArray or PoseArray); topics: {_describe(topics)}",
            )
        return topic, kind
    first = () if mapping is None else ("poses",) if mapping.order else ("tf",)
    for kind in dict.fromkeys((*first, "markers", "tf", "poses")):
        names = [
            n for n, t in topics.items() if _KINDS.get(t.msgtype or "") == kind and n != TF_STATIC
        ]
        if len(names) > 1:
            raise ConversionError(
                path, f"several {kind} topics ({', '.join(sorted(names))}); pass topic"
            )
        if names:
            return names[0], kind
    raise ConversionError(
        path,
        "no skeleton topic (tf, visualization_msgs/MarkerArray, "
        f"geometry_msgs/PoseArray); topics: {_describe(topics)}",
    )


class RosbagReader(FileReader):
    """Reads one skeleton topic of a ROS 1 or ROS 2 bag into the common schema.

    ``topic`` picks the topic (see :func:`select_topic`), ``mapping`` is a mapping TOML path
    (tf: default the built-in tracker names; PoseArray: required), ``fixed_frame`` the tf
    frame joints are composed into (tf only).
    """

    def __init__(
        self,
        path: str | Path,
        source: str | None = None,
        topic: str | None = None,
        mapping: str | Path | None = None,
        fixed_frame: str | None = None,
        batch_rows: int = DEFAULT_BATCH_ROWS,
        **options: Unpack[ReaderOptions],
    ) -> None:
        super().__init__(path, source, batch_rows, **options)
        self.requested, self.fixed_frame = topic, fixed_frame
        self.mapping = None if mapping is None else load_mapping(mapping)
        self._stack = ExitStack()
        self._done, self._total = 0, 1
        self._frame = -1
        self._frame_start: int | None = None

    def _enter(self) -> None:
        self._bag = self._stack.enter_context(open_bag(self.path))
        self._setup()

    def where(self) -> str:
        """The message being decoded."""
        return f"message {self._done} of {getattr(self, 'topic', 'the bag')}"

    def close(self) -> None:
        """Close the bag; safe to call twice."""
        self._stack.close()

    def _setup(self) -> None:
        topics = self._bag.topics
        self.topic, kind = select_topic(topics, self.requested, self.mapping, self.path)
        self._connections = [c for c in self._bag.connections if c.topic == self.topic]
        static = (
            [c for c in self._bag.connections if c.topic == TF_STATIC and c.msgtype in TF_TYPES]
            if kind == "tf"
            else []
        )
        self.store = _typestore(
            self._bag, {c.msgtype for c in self._connections + static}, self.path
        )
        self._kind = self._make_kind(kind, static)
        skipped = sorted(set(topics) - {self.topic, TF_STATIC if static else ""})
        if skipped:
            self.report.notes.append(f"topics not converted: {', '.join(skipped)}")
        self._total = max(sum(c.msgcount for c in self._connections), 1)
        fmt = FORMAT_ROS2 if self._bag.is2 else FORMAT_ROS1
        self.meta = describe_file(
            self, self._kind.model, self._kind.coordinates, fmt, None, sha256=_bag_sha256(self.path)
        )
        self.schema = make_schema(self.meta, orientations=True)

    def _make_kind(self, kind: str, static: list[Connection]) -> _Kind:
        if kind != "tf" and self.fixed_frame is not None:
            raise ConversionError(
                self.path,
                f"fixed_frame applies to tf skeletons; {self.topic} "
                "positions stay in their message's frame",
            )
        if kind == "markers":
            if self.mapping is not None:
                raise ConversionError(
                    self.path,
                    f"{self.topic} holds Azure Kinect bodies in "
                    "k4abt joint order; a mapping applies to tf and PoseArray",
                )
            return _MarkerBodies(self.report, self._first_frame_id())
        if kind == "poses":
            if self.mapping is None or not self.mapping.order:
                raise ConversionError(
                    self.path,
                    f"{self.topic} is a PoseArray: give a mapping "
                    "TOML with order = [joint names, one per pose]",
                )
            return _PoseJoints(self.mapping, self.report)
        if self.mapping is not None and not self.mapping.patterns:
            raise ConversionError(self.path, "the mapping has no [joints] table for tf frames")
        tf = _TfSkeletons(
            self.mapping or builtin_mapping(), self.fixed_frame, self.report, self.path
        )
        for message, _ in self._messages(static):
            tf.add_static(message)
        return tf

    def _first_frame_id(self) -> str:
        """The frame of the topic's first marker: it decides the coordinate convention."""
        for message, _ in self._messages(self._connections):
            if message.markers:
                return str(message.markers[0].header.frame_id)
        return ""

    def _messages(self, connections: list[Connection]) -> Iterator[tuple[Any, int]]:
        """Decoded messages with their record times; a damaged bag is a ConversionError
        naming the message."""
        if not connections:
            return
        stream = self._bag.messages(connections=connections)
        decode = self.store.deserialize_cdr if self._bag.is2 else self.store.deserialize_ros1
        count = 0
        while True:
            try:
                item = next(stream, None)
                if item is None:
                    return
                message = decode(item[2], item[0].msgtype)
            except Exception as err:
                raise ConversionError(
                    self.path,
                    f"damaged bag: {err}",
                    f"message {count + 1} of {connections[0].topic}",
                ) from err
            count += 1
            yield message, item[1]

    def position(self) -> int:
        """Bytes consumed, estimated from the share of the topic's messages read."""
        return self.path.stat().st_size * min(self._done, self._total) // self._total

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """Rows in the order their time steps complete, ``batch_rows`` at a time."""
        rows: list[_Row] = []
        for message, bag_ns in self._messages(self._connections):
            self._done += 1
            self.report.records += 1
            rows.extend(self._kind.rows(message, bag_ns))
            while len(rows) >= self.batch_rows:
                yield self._batch(rows[: self.batch_rows])
                rows = rows[self.batch_rows :]
        rows.extend(self._kind.finish())
        for start in range(0, len(rows), self.batch_rows):
            yield self._batch(rows[start : start + self.batch_rows])

    def _batch(self, rows: list[_Row]) -> pa.RecordBatch:
        self.report.rows += len(rows)
        times = np.array([r.t_ns for r in rows], dtype=np.int64)
        return build_batch(
            self.schema,
            self.source,
            frame=self._frame_numbers(times),
            device_timestamp_ns=times,
            body_id=np.array([r.body_id for r in rows]),
            positions=np.stack([r.positions for r in rows]),
            tracking_state=np.stack([r.tracking for r in rows]),
            orientations=np.stack([r.orientations for r in rows]),
        )

    def _frame_numbers(self, times: np.ndarray) -> np.ndarray:
        """A new frame whenever a row's time leaves the tolerance window of the frame's first
        row, so the bodies of one instant share a frame."""
        tolerance = self.mapping.tolerance_ns if self.mapping else round(STAMP_TOLERANCE_MS * 1e6)
        frames = np.empty(len(times), dtype=np.int64)
        for i, t in enumerate(times.tolist()):
            if self._frame_start is None or abs(t - self._frame_start) > tolerance:
                self._frame, self._frame_start = self._frame + 1, t
            frames[i] = self._frame
        return frames
