"""BVH motion capture files: a joint hierarchy, then one line of channel values per frame.

Layout: ``HIERARCHY``, then ``ROOT name { OFFSET x y z  CHANNELS n ...  JOINT name {...}
End Site { OFFSET x y z } }`` nested to any depth (a name runs to the end of its line, spaces
and all, as 3ds Max Biped writes ``Bip01 L Thigh``), then ``MOTION``, ``Frames: N``,
``Frame Time: s`` and N lines of numbers, the channels of every joint in hierarchy order.
Any joint may have any channels (6-channel joints beyond the root are common in game rigs),
in any order: the rotation channels compose in the order listed (``Zrotation Xrotation
Yrotation`` is R = Rz Rx Ry, so the last listed axis acts first on the child's offset).
A joint's position channels *replace* its OFFSET on those axes, as Blender and PyMO read
them: files whose root OFFSET and root position both hold the standing height stay upright.
Some exporters (iClone) write the hips' position channels as a displacement *from* their
OFFSET instead (the OFFSET holding the hip height, the Yposition near zero): then, judged on
the first chunk, they are added to it (:meth:`Hierarchy.added_columns`), else the feet would
sink the OFFSET's height below the floor.

Forward kinematics runs vectorised over the frames of a chunk (one numpy pass per joint),
so memory is bounded by ``batch_rows`` whatever the file's length. End Sites become joints
named ``<parent>_end``. Rows carry global positions in metres and global joint orientations
(w, x, y, z), tracking state 2 everywhere (mocap semantics: present).

Units are rarely stated: the ``units`` option names them (m, cm, mm, inch, cmu, or a factor
in metres per file unit), else they are inferred from the stature: the rest pose's height, or
a standing frame's when no unit makes the rest pose an adult (see :func:`resolve_units`). A
leading reference pose (a T-pose, or the rest pose itself: every joint rotation zero, as DAZ
exports start) is kept and flagged in the report.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Unpack

import numpy as np
import pyarrow as pa

from converters.base import (
    DEFAULT_BATCH_ROWS,
    ReaderOptions,
    RowTextReader,
    TextReader,
    describe_file,
    parse_numbers,
)
from converters.bounds import float_ns
from converters.errors import ConversionError
from converters.schema import TRACKED, build_batch, make_schema
from converters.skeletons import SkeletonModel

FORMAT = "bvh"
COORDINATES = "bvh_y_up"

UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    # The CMU database's ASF skeletons scale inches by 1/0.45 ("length 0.45" in their
    # headers); cgspeed's BVH conversions keep that unit: 0.0254 / 0.45 m.
    "cmu": 0.056444,
}

STATURE_RANGE_M = (1.4, 2.1)
"""Stature of an adult, m, rigs of tall characters included."""
EXTENT_SHORT = 0.9
"""The top-to-bottom joint extent of a standing pose is up to 10 % short of the stature (the
lowest joint, ankle or toe, above the floor; the head's last joint below the crown): the
extents accepted are ``EXTENT_SHORT * STATURE_RANGE_M[0]`` to ``STATURE_RANGE_M[1]``."""
ADDED_OFFSET_SHARE = 0.25  # an OFFSET this share of the rest height holds a height (above)

# A leading frame is a reference T-pose when its pose (root removed) jumps to the next frame
# by more than this many times the largest of the following steps, and its horizontal span
# is at least this share of its height (arms spread; a standing pose is about 0.3).
TPOSE_JUMP_FACTOR = 5.0
TPOSE_SPAN_RATIO = 0.8
TPOSE_STEPS = 30  # following steps the jump is compared with

_CHANNEL_NAMES = {f"{axis}{kind}".lower(): f"{axis.upper()}{kind}"
                  for axis in "xyz" for kind in ("position", "rotation")}  # fmt: skip
_AXES = {"X": 0, "Y": 1, "Z": 2}


def sniff(head: str) -> bool:
    """True when the text starts like a BVH file: the word HIERARCHY."""
    return head.lstrip("\ufeff \t\r\n").upper().startswith("HIERARCHY")


@dataclass(frozen=True)
class BvhJoint:
    """One joint of the hierarchy: its parent's index (-1 for a root), offset and channels."""

    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: tuple[str, ...]
    line: int
    end_site: bool = False


def axis_rotation(axis: int, radians: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` about axis 0, 1 or 2 (x, y, z) by ``radians``."""
    c, s = np.cos(radians), np.sin(radians)
    out = np.zeros((*np.shape(radians), 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def forward_kinematics(
    parents: Sequence[int],
    translations: Sequence[np.ndarray],
    rotations: Sequence[np.ndarray | None],
    n_frames: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Global positions ``(F, J, 3)`` and rotations ``(F, J, 3, 3)`` of a joint tree.

    ``translations[j]`` is joint j's position in its parent's frame, ``(3,)`` or ``(F, 3)``
    (a root's: in the world); ``rotations[j]`` its rotation relative to the parent,
    ``(F, 3, 3)`` or None for none. Parents come before their children. One loop over the
    joints, each step vectorised over the frames.
    """
    positions = np.empty((n_frames, len(parents), 3))
    glob = np.empty((n_frames, len(parents), 3, 3))
    for j, parent in enumerate(parents):
        local = np.broadcast_to(translations[j], (n_frames, 3))
        if parent < 0:
            positions[:, j] = local
            base = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
        else:
            base = glob[:, parent]
            positions[:, j] = positions[:, parent] + (base @ local[..., None])[..., 0]
        rotation = rotations[j]
        glob[:, j] = base if rotation is None else base @ rotation
    return positions, glob


def quaternions(rotations: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), w >= 0, of rotation matrices ``(..., 3, 3)``."""
    m = rotations
    d0, d1, d2 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    q = 0.5 * np.sqrt(np.maximum(0.0, np.stack(
        [1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2], axis=-1
    )))  # fmt: skip
    q[..., 1] = np.copysign(q[..., 1], m[..., 2, 1] - m[..., 1, 2])
    q[..., 2] = np.copysign(q[..., 2], m[..., 0, 2] - m[..., 2, 0])
    q[..., 3] = np.copysign(q[..., 3], m[..., 1, 0] - m[..., 0, 1])
    return np.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True))


@dataclass(frozen=True)
class Hierarchy:
    """A parsed HIERARCHY: joints in file order (parents first), channels in file order."""

    joints: tuple[BvhJoint, ...]

    @property
    def n_channels(self) -> int:
        """Numbers on each MOTION line."""
        return sum(len(j.channels) for j in self.joints)

    @property
    def parents(self) -> list[int]:
        """Parent index of each joint, -1 for roots."""
        return [j.parent for j in self.joints]

    def model(self) -> SkeletonModel:
        """The skeleton model of this file: its own joint names, a bone per parent link."""
        names = tuple(j.name for j in self.joints)
        bones = tuple((j.parent, i) for i, j in enumerate(self.joints) if j.parent >= 0)
        return SkeletonModel(name=f"bvh:{self.joints[0].name}", joints=names, bones=bones)

    def rest_positions(self) -> np.ndarray:
        """``(J, 3)`` joint positions of the rest pose (offsets only), file units."""
        offsets = [np.array(j.offset) for j in self.joints]
        return np.asarray(forward_kinematics(self.parents, offsets, [None] * len(offsets), 1)[0][0])

    def added_columns(self, values: np.ndarray) -> frozenset[int]:
        """Position channels (columns of ``values (F, channels)``) that are displacements from
        the joint's OFFSET rather than replacements of it: those of a joint whose OFFSET
        holds a height (over :data:`ADDED_OFFSET_SHARE` of the rest pose's: the hips above
        the root or the floor) while its Yposition values stay near zero (median under a
        tenth of it), as iClone writes them."""
        height = float(np.ptp(self.rest_positions()[:, 1]))
        added: set[int] = set()
        column = 0
        for joint in self.joints:
            columns = range(column, column + len(joint.channels))
            column += len(joint.channels)
            if "Yposition" not in joint.channels or not len(values):
                continue
            lift = joint.offset[1]
            y = values[:, columns[joint.channels.index("Yposition")]]
            if abs(lift) > ADDED_OFFSET_SHARE * height and np.median(np.abs(y)) < 0.1 * abs(lift):
                added.update(c for c, ch in zip(columns, joint.channels, strict=True)
                             if ch.endswith("position"))  # fmt: skip
        return frozenset(added)

    def zero_rotations(self, row: np.ndarray) -> bool:
        """True when a frame's ``row (channels,)`` turns no joint below the roots: the rest
        pose itself (a reference frame some exporters write first)."""
        column, turns = 0, []
        for joint in self.joints:
            for channel in joint.channels:
                if joint.parent >= 0 and channel.endswith("rotation"):
                    turns.append(row[column])
                column += 1
        return bool(turns) and bool(np.all(np.abs(turns) < 1e-6))

    def forward_kinematics(
        self, values: np.ndarray, added: frozenset[int] = frozenset()
    ) -> tuple[np.ndarray, np.ndarray]:
        """Global positions ``(F, J, 3)`` (file units) and rotations of ``(F, channels)``;
        the position channels of ``added`` add to the OFFSET instead of replacing it."""
        translations: list[np.ndarray] = []
        rotations: list[np.ndarray | None] = []
        column = 0
        for joint in self.joints:
            local = np.array(joint.offset)
            rotation = None
            for channel in joint.channels:
                axis, angles = _AXES[channel[0]], values[:, column]
                if channel.endswith("position"):
                    local = np.broadcast_to(local, (len(values), 3)).copy()
                    local[:, axis] = angles + (joint.offset[axis] if column in added else 0.0)
                else:
                    step = axis_rotation(axis, np.radians(angles))
                    rotation = step if rotation is None else rotation @ step
                column += 1
            translations.append(local)
            rotations.append(rotation)
        return forward_kinematics(self.parents, translations, rotations, len(values))


class _Words:
    """The hierarchy's words in file order; braces count as words even glued to a name.

    Lines are read lazily, so after the last word of ``Frame Time: s`` the file stands at the
    first MOTION line.
    """

    def __init__(self, reader: TextReader) -> None:
        self.reader = reader
        self._line: list[str] = []  # the current line's words not yet taken, reversed
        self._words = self._generate()

    def _generate(self) -> Iterator[str]:
        while (line := self.reader.readline()) is not None:
            self._line = line.replace("{", " { ").replace("}", " } ").split()[::-1]
            while self._line:
                yield self._line.pop()

    def name(self, what: str) -> str:
        """A joint name: the next word and the rest of its line up to a brace, so names
        with spaces (3ds Max Biped's ``Bip01 L Thigh``) stay whole."""
        words = [self.next(what)]
        while self._line and self._line[-1] not in ("{", "}"):
            words.append(self._line.pop())
        return " ".join(words)

    def next(self, what: str) -> str:
        """The next word; the end of the file here is a truncation naming ``what``."""
        word = next(self._words, None)
        if word is None:
            raise self.reader.error(f"file ends where {what} should be (truncated?)",
                                    self.reader.line_no + 1)  # fmt: skip
        return word

    def expect(self, keyword: str) -> None:
        """Consume ``keyword`` (case-insensitive) or raise naming what was found."""
        word = self.next(repr(keyword))
        if word.upper() != keyword.upper():
            raise self.error(f"expected {keyword!r}, found {word!r}")

    def number(self, what: str) -> float:
        """The next word as a finite number."""
        word = self.next(what)
        try:
            value = float(word)
        except ValueError:
            value = float("nan")
        if not np.isfinite(value):
            raise self.error(f"{what} must be a number, found {word!r}")
        return value

    def error(self, message: str) -> ConversionError:
        """A malformed-hierarchy error at the current line."""
        return self.reader.error(f"malformed hierarchy: {message}")


def _parse_channels(words: _Words) -> tuple[str, ...]:
    line = words.reader.line_no
    count = words.number("the channel count")
    if count != int(count) or count < 0:
        raise words.error(f"channel count must be a whole number, found {count:g}")
    channels = []
    for _ in range(int(count)):
        word = words.next("a channel name")
        if word.lower() not in _CHANNEL_NAMES:
            raise words.reader.error(
                f"unknown channel name {word!r} (CHANNELS on line {line} announces {int(count)}; "
                f"known: {', '.join(_CHANNEL_NAMES.values())})"
            )
        channels.append(_CHANNEL_NAMES[word.lower()])
    if len(set(channels)) < len(channels):
        raise words.error(f"a channel appears twice in {' '.join(channels)}")
    return tuple(channels)


def _parse_joint(words: _Words, joints: list[BvhJoint], parent: int, name: str,
                 end_site: bool = False) -> None:  # fmt: skip
    """Parse ``{ ... }`` of one joint, appending it and (after it) its descendants."""
    line = words.reader.line_no
    words.expect("{")
    index = len(joints)
    joints.append(BvhJoint(name, parent, (0.0, 0.0, 0.0), (), line, end_site))
    offset: tuple[float, float, float] | None = None
    while (word := words.next("'}'")) != "}":
        key = word.upper()
        if key == "OFFSET":
            offset = (words.number("x"), words.number("y"), words.number("z"))
        elif key == "CHANNELS" and not end_site:
            joints[index] = replace(joints[index], channels=_parse_channels(words))
        elif key == "JOINT" and not end_site:
            _parse_joint(words, joints, index, words.name("a joint name"))
        elif key == "END" and not end_site:
            words.expect("Site")
            _parse_joint(words, joints, index, f"{name}_end", end_site=True)
        else:
            raise words.error(f"unexpected {word!r} inside {name!r}")
    if offset is None:
        raise words.error(f"{name!r} (line {line}) has no OFFSET")
    joints[index] = replace(joints[index], offset=offset)


def _unique_names(joints: list[BvhJoint], reader: TextReader) -> tuple[BvhJoint, ...]:
    """Refuse duplicated joint names; rename an End Site whose name a joint already has."""
    named = [j.name for j in joints if not j.end_site]
    for i, name in enumerate(named):
        if name in named[:i]:
            second = [j for j in joints if j.name == name][1]
            raise reader.error(f"malformed hierarchy: joint name {name!r} appears twice",
                               second.line)  # fmt: skip
    taken, out = set(named), []
    for joint in joints:
        if joint.end_site:
            name, n = joint.name, 2
            while name in taken:
                name, n = f"{joint.name}{n}", n + 1
            taken.add(name)
            joint = replace(joint, name=name)
        out.append(joint)
    return tuple(out)


def parse_header(reader: TextReader) -> tuple[Hierarchy, int, float]:
    """Read HIERARCHY through ``Frame Time``: the hierarchy, frame count and frame time (s)."""
    words = _Words(reader)
    if words.next("HIERARCHY").upper() != "HIERARCHY":
        raise reader.error("not a BVH file: it must start with HIERARCHY")
    joints: list[BvhJoint] = []
    while (word := words.next("MOTION").upper()) == "ROOT":
        try:
            _parse_joint(words, joints, -1, words.name("the root's name"))
        except RecursionError as err:  # hundreds of nested JOINTs: not a skeleton
            raise words.error("joints nested too deep") from err
    if word != "MOTION" or not joints:
        raise words.error(f"expected ROOT{' or MOTION' if joints else ''}, found {word!r}")
    words.expect("Frames:")
    n_frames = words.number("the frame count")
    if n_frames != int(n_frames) or n_frames < 0:
        raise words.error(f"frame count must be a whole number, found {n_frames:g}")
    words.expect("Frame")
    words.expect("Time:")
    frame_time = words.number("the frame time")
    if frame_time <= 0:
        raise words.error(f"frame time must be positive, found {frame_time:g}")
    return Hierarchy(_unique_names(joints, reader)), int(n_frames), frame_time


def resolve_units(units: str | float | None, rest: np.ndarray, path: Path,
                  frames: np.ndarray | None = None) -> tuple[float, str]:  # fmt: skip
    """Metres per file unit, and a report note saying where it came from.

    ``units``: a name of :data:`UNITS`, a factor (number, or a number as text), or None to
    infer it from the stature. The stature is measured as the top-to-bottom joint extent of
    the rest pose (``rest`` ``(J, 3)``, file units), else of the most upright of ``frames``
    ``(F, J, 3)`` (a standing frame, when the rest pose is not standing); the unit chosen
    makes it an adult's (:data:`STATURE_RANGE_M`, the extent up to :data:`EXTENT_SHORT`
    short of it), nearest the middle. When no unit does for either, the nearest to that
    range, with a warning in the note.
    """
    if units is not None:
        factor = UNITS.get(str(units).lower())
        if factor is None:
            try:
                factor = float(units)
            except ValueError:
                factor = float("nan")
            if not np.isfinite(factor) or factor <= 0:
                raise ConversionError(path, f"unknown units {units!r}: give one of "
                                      f"{', '.join(UNITS)} or metres per file unit")  # fmt: skip
        return factor, f"units {units} given: {factor:g} m per file unit"
    heights = [("rest pose", float(np.ptp(rest[:, 1])))]
    if frames is not None and len(frames):
        heights.append(("most upright frame", float(np.ptp(frames[..., 1], axis=-1).max())))
    if heights[0][1] <= 0:
        raise ConversionError(path, "cannot infer units: the rest pose has no height; "
                              "give the units option (--units)")  # fmt: skip
    low, high = EXTENT_SHORT * STATURE_RANGE_M[0], STATURE_RANGE_M[1]
    middle = np.sqrt(low * high)

    def score(height: float, factor: float) -> tuple[float, float]:
        metres = height * factor
        return max(np.log(low / metres), np.log(metres / high), 0.0), abs(np.log(metres / middle))

    # Per measure in order, the best unit; the first measure an adult's unit fits wins.
    best = [min((score(h, f), name, f, h, where) for name, f in UNITS.items())
            for where, h in heights if h > 0]  # fmt: skip
    fitting = [b for b in best if b[0][0] == 0]
    (_, name, factor, height, where) = fitting[0] if fitting else best[0]
    note = f"units inferred as {name} ({factor:g} m): {where} height {height * factor:.2f} m"
    if not fitting:
        note += (f", outside the {STATURE_RANGE_M[0]}-{STATURE_RANGE_M[1]} m of an adult: "
                 "check it, or give the units option (--units)")  # fmt: skip
    return factor, note


def leading_tpose(positions: np.ndarray, root: int = 0, rest_pose: bool = False) -> bool:
    """True when frame 0 of ``positions (F, J, 3)`` (metres, y up) is a reference pose:
    a jump to frame 1 far larger than any of the following steps, and either arms spread
    (a T-pose: horizontal span near the height) or ``rest_pose`` (frame 0 turns no joint,
    the hierarchy's own pose whatever it is). Needs three frames."""
    if len(positions) < 3:
        return False
    pose = positions[: TPOSE_STEPS + 2] - positions[: TPOSE_STEPS + 2, root : root + 1]
    steps = np.linalg.norm(np.diff(pose, axis=0), axis=2).max(axis=1)
    first = pose[0]
    flat = first[:, [0, 2]]
    span = np.linalg.norm(flat[:, None] - flat[None], axis=2).max()
    height = np.ptp(first[:, 1])
    return bool(steps[0] > TPOSE_JUMP_FACTOR * steps[1:].max()
                and (rest_pose or span >= TPOSE_SPAN_RATIO * height))  # fmt: skip


class BvhReader(RowTextReader):
    """Reads a BVH file into the common schema, a chunk of frames at a time.

    ``leading_tpose`` is known once the first batch is read: True when frame 0 is a
    reference T-pose (kept in the output, noted in the report).
    """

    def __init__(self, path: str | Path, source: str | None = None,
                 batch_rows: int = DEFAULT_BATCH_ROWS,
                 units: str | float | None = None,
                 **options: Unpack[ReaderOptions]) -> None:  # fmt: skip
        super().__init__(path, source, batch_rows, **options)
        self.units = units
        self.leading_tpose = False
        self._added: frozenset[int] = frozenset()
        self._units_again = False

    def _open(self) -> None:
        self.hierarchy, self.n_frames, self.frame_time_s = parse_header(self)
        self.scale, note = resolve_units(self.units, self.hierarchy.rest_positions(), self.path)
        # No unit made the rest pose an adult: the first chunk's most upright frame decides.
        self._units_again = self.units is None and "outside" in note
        self._units_note = len(self.report.notes)
        self.report.notes.append(note)
        self.meta = describe_file(
            self, self.hierarchy.model(), COORDINATES, FORMAT, 1.0 / self.frame_time_s
        )
        self.schema = make_schema(self.meta, orientations=True)

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """One batch per ``batch_rows`` frames; blank lines are skipped.

        Fewer lines than ``Frames:`` announces is a truncated file: refused, or with
        ``allow_truncated`` the complete frames converted (a cut last line never is)."""
        done = 0
        for lines, numbers in self.line_chunks():
            if done + len(lines) > self.n_frames:
                raise self.error(f"data after the last of the {self.n_frames} frames the "
                                 "header announces", numbers[self.n_frames - done])  # fmt: skip
            if done + len(lines) < self.n_frames:  # acts on the file's last line only
                self.drop_partial(
                    lines, numbers, self.n_frames - done - len(lines) + 1, self.n_frames
                )
            if lines:
                values = parse_numbers(self, lines, numbers.__getitem__,
                                       self.hierarchy.n_channels, " ")  # fmt: skip
                yield self._batch(values, done)
                done += len(lines)
        if done < self.n_frames and not self.report.truncated:
            self.truncated(f"file ends after {done} of the {self.n_frames} frames its "
                           "header announces (Frames:)", self.n_frames - done,
                           f"line {self.line_no + 1}")  # fmt: skip

    def _batch(self, values: np.ndarray, first_frame: int) -> pa.RecordBatch:
        if first_frame == 0:  # the first chunk settles the position channels' convention
            self._added = self.hierarchy.added_columns(values)
        positions, rotations = self.hierarchy.forward_kinematics(values, self._added)
        if first_frame == 0 and self._units_again:
            self.scale, note = resolve_units(None, self.hierarchy.rest_positions(), self.path,
                                             positions)  # fmt: skip
            self.report.notes[self._units_note] = note
        positions *= self.scale
        rest_pose = first_frame == 0 and self.hierarchy.zero_rotations(values[0])
        if first_frame == 0 and leading_tpose(positions, rest_pose=rest_pose):
            self.leading_tpose = True
            kind = "T-pose" if leading_tpose(positions) else "rest pose"
            self.report.notes.append(f"frame 0 is a reference {kind}, not motion (kept)")
        if first_frame == 0 and self._added:
            self.report.notes.append("position channels added to the OFFSET (displacements "
                                     "from it, not replacements)")  # fmt: skip
        frames = np.arange(first_frame, first_frame + len(values), dtype=np.int64)
        self.report.rows += len(values)
        return build_batch(
            self.schema, self.source, frame=frames,
            device_timestamp_ns=float_ns(frames * (self.frame_time_s * 1e9), "frame time",
                                         self.path),
            body_id=np.zeros(len(values), dtype=np.int64), positions=positions,
            tracking_state=np.full(positions.shape[:2], TRACKED, dtype=np.uint8),
            orientations=quaternions(rotations),
        )  # fmt: skip
