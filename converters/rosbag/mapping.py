"""Mapping TOMLs: which tf frame (or PoseArray pose) is which joint of which skeleton."""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from converters.errors import ConversionError
from converters.rosbag.bags import (
    STAMP_TOLERANCE_MS,
)
from converters.skeletons import KINECT_V2, SkeletonModel, get_model, model_from_names


@dataclass(frozen=True)
class FramePattern:
    """tf frame names of one tracker: a regex with a ``joint`` group (and optionally ``body``)
    and the joint each ``joint`` value stands for (an index into the mapping's model)."""

    regex: re.Pattern[str]
    joints: dict[str, int]


@dataclass
class Mapping:
    """Frames or poses onto the joints of ``model``."""

    model: SkeletonModel
    patterns: tuple[FramePattern, ...] = ()
    order: tuple[int | None, ...] = ()  # PoseArray: the joint of each pose (None: skip it)
    tolerance_ns: int = round(STAMP_TOLERANCE_MS * 1e6)
    name: str = ""
    _cache: dict[str, tuple[int, int] | None] = field(default_factory=dict, repr=False)

    def match(self, frame: str) -> tuple[int, int] | None:
        """(joint index, body id) of a tf frame name, or None when it is no joint frame."""
        if frame not in self._cache:
            self._cache[frame] = self._match(frame)
        return self._cache[frame]

    def _match(self, frame: str) -> tuple[int, int] | None:
        for pattern in self.patterns:
            if frame in pattern.joints:
                return pattern.joints[frame], 0
            found = pattern.regex.fullmatch(frame)
            if found and found["joint"] in pattern.joints:
                body = found.groupdict().get("body")
                return pattern.joints[found["joint"]], int(body) if body else 0
        return None


_NITE_CENTRE = {"head": "Head", "neck": "Neck", "torso": "SpineMid"}
_NITE_SIDED = {
    "shoulder": "Shoulder",
    "elbow": "Elbow",
    "hand": "Hand",
    "hip": "Hip",
    "knee": "Knee",
    "foot": "Foot",
}


def _nite_joints(swap_sides: bool) -> dict[str, int]:
    """NiTE's 15 joint names onto Kinect v2 joints; ``swap_sides``: ``left_*`` is the person's
    right (openni_tracker, see the module docstring)."""
    table = {nite: KINECT_V2.index(v2) for nite, v2 in _NITE_CENTRE.items()}
    for side, v2_side in (
        (("left", "Right"), ("right", "Left"))
        if swap_sides
        else (("left", "Left"), ("right", "Right"))
    ):
        table |= {
            f"{side}_{nite}": KINECT_V2.index(v2 + v2_side) for nite, v2 in _NITE_SIDED.items()
        }
    return table


OPENNI_TRACKER = FramePattern(
    re.compile(r"(?:.*/)?(?P<joint>[a-z_]+)_(?P<body>\d+)"), _nite_joints(swap_sides=True)
)
KINECT2_TRACKER = FramePattern(
    re.compile(r"(?:.*/)?user_(?P<body>\d+)/(?P<joint>[a-z_]+)"), _nite_joints(swap_sides=False)
)
DEFAULT_FRAME_REGEX = r"(?P<joint>.+?)(?:_(?P<body>\d+))?"
_MAPPING_KEYS = {"skeleton", "frame", "joints", "order", "bones", "stamp_tolerance_ms"}


def builtin_mapping() -> Mapping:
    """openni_tracker and kinect2_tracker frame names onto Kinect v2 joints."""
    return Mapping(
        KINECT_V2,
        (OPENNI_TRACKER, KINECT2_TRACKER),
        name="built-in openni_tracker / kinect2_tracker names",
    )


def load_mapping(path: str | Path) -> Mapping:
    """A mapping TOML: ``[joints]`` (tf frame name without its body suffix -> joint name),
    or ``order`` (PoseArray: one joint name per pose, ``""`` to skip one), and optionally
    ``skeleton`` (a built-in model the joint names belong to; default: a model of the named
    joints, with ``bones`` as pairs of names), ``frame`` (a regex with groups ``joint`` and
    ``body``, default ``name`` or ``name_<body>``) and ``stamp_tolerance_ms``."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConversionError(path, f"cannot read the mapping: {err}") from err
    if unknown := sorted(set(doc) - _MAPPING_KEYS):
        raise ConversionError(
            path, f"unknown mapping key {unknown[0]!r} (known: {', '.join(sorted(_MAPPING_KEYS))})"
        )
    _check_types(path, doc)
    joints, order = doc.get("joints", {}), doc.get("order", [])
    if not joints and not order:
        raise ConversionError(path, "a mapping needs [joints] (tf frames) or order (PoseArray)")
    model = _mapping_model(path, doc, [*joints.values(), *order])

    def index(name: str, key: str) -> int:
        try:
            return model.index(name)
        except KeyError as err:
            raise ConversionError(path, f"{err.args[0]}", key) from err

    try:
        regex = re.compile(doc.get("frame", DEFAULT_FRAME_REGEX))
    except re.error as err:
        raise ConversionError(path, f"frame is not a regular expression: {err}", "frame") from err
    if "joint" not in regex.groupindex:
        raise ConversionError(path, "the frame regex needs a group (?P<joint>...)", "frame")
    pattern = FramePattern(regex, {frame: index(j, "joints") for frame, j in joints.items()})
    return Mapping(
        model,
        (pattern,) if joints else (),
        tuple(index(j, "order") if j else None for j in order),
        round(float(doc.get("stamp_tolerance_ms", STAMP_TOLERANCE_MS)) * 1e6),  # checked above
        name=path.name,
    )


MAX_STAMP_TOLERANCE_MS = 1000.0
"""Largest ``stamp_tolerance_ms``: a skeleton's joint frames lie microseconds to a few ms
apart; a second would merge separate frames of a 30 Hz tracker."""


def _check_types(path: Path, doc: dict[str, Any]) -> None:
    """Refuse a mapping value of the wrong type, naming its key and what it should be."""

    def fail(key: str, expected: str) -> ConversionError:
        return ConversionError(
            path, f"{key} must be {expected}, found {type(doc[key]).__name__} {doc[key]!r}", key
        )

    for key in ("skeleton", "frame"):
        if key in doc and not isinstance(doc[key], str):
            raise fail(key, "a string")
    joints = doc.get("joints", {})
    if not isinstance(joints, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in joints.items()
    ):
        raise fail("joints", 'a table of frame name = "joint name" strings')
    order = doc.get("order", [])
    if not isinstance(order, list) or not all(isinstance(j, str) for j in order):
        raise fail("order", 'a list of joint-name strings ("" to skip a pose)')
    bones = doc.get("bones", [])
    if not isinstance(bones, list) or not all(
        isinstance(b, list) and len(b) == 2 and all(isinstance(n, str) for n in b) for b in bones
    ):
        raise fail("bones", 'a list of ["parent", "child"] joint-name pairs')
    if "stamp_tolerance_ms" in doc:
        value = doc["stamp_tolerance_ms"]
        if (
            not isinstance(value, int | float)
            or isinstance(value, bool)
            or not 0 <= value <= MAX_STAMP_TOLERANCE_MS
        ):
            raise fail("stamp_tolerance_ms", f"a number of ms from 0 to {MAX_STAMP_TOLERANCE_MS:g}")


def _mapping_model(path: Path, doc: dict[str, Any], names: list[str]) -> SkeletonModel:
    if "skeleton" in doc:
        try:
            return get_model(doc["skeleton"])
        except KeyError as err:
            raise ConversionError(path, err.args[0], "skeleton") from err
    unique = list(dict.fromkeys(n for n in names if n))
    bones = [tuple(b) for b in doc.get("bones", [])]
    if any(len(b) != 2 or b[0] not in unique or b[1] not in unique for b in bones):
        raise ConversionError(path, "bones must be pairs of the mapping's joint names", "bones")
    return model_from_names(f"ros:{path.stem}", unique, bones)
