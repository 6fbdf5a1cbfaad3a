"""True motions for the simulator: a subject's Kinect v2 joints over time, from BVH or built in.

A :class:`Motion` holds the 25 Kinect v2 joints in metres in a y-up world, the floor at
y = 0, the subject centred at the origin and facing +z at the start (:func:`place`), so the
centre Kinect of a rig stands on +z looking back at them.

BVH files are mapped onto the Kinect v2 joints by name (:func:`map_joints`): per rig family
(:mod:`kinlog.simulate.rigs`: iClone CC, Mixamo, 3ds Max Biped, DAZ/Poser, Blender/Rigify,
CMU/cgspeed, MotionBuilder/HumanIK, generic) per Kinect joint an ordered list of candidates,
matched against the BVH names with side, namespace and rig prefix stripped; the first family
that finds every required joint wins. A skeleton no family names is mapped by its structure
(topology and rest pose, reported in the notes); a TOML file can name any joint's source
instead, over either. Joints the BVH lacks (hand tips and thumbs in most files, the neck or
the spine's middle in some) are derived from their neighbours in Kinect v2 proportions. A
leading reference frame (the converter flags it: a T-pose, or the rest pose) is dropped, and
the lowest foot over the clip is put on the floor whatever height the file's floor had.

The built-in motions (:data:`BUILTIN_MOTIONS`) are driven joint angles on a Kinect v2
skeleton of constant bone lengths, so the simulator needs no file. Their tempo wanders
(seeded), so no two cycles are alike and clock offsets stay identifiable from the motion.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from converters.bvh import BvhReader, axis_rotation, forward_kinematics
from converters.schema import positions_array
from converters.skeletons import KINECT_V2
from kinlog.errors import KinlogError
from kinlog.simulate.rigs import (
    GENERIC,
    REQUIRED,
    StructureError,
    families_for,
    map_by_structure,
    side_and_part,
)

JOINTS = KINECT_V2.joints
_IDX = {name: i for i, name in enumerate(JOINTS)}
SPINE_BASE = _IDX["SpineBase"]
FEET = [_IDX[j] for j in ("AnkleLeft", "AnkleRight", "FootLeft", "FootRight")]
SIDES = ("Left", "Right")
DEFAULT_RATE_HZ = 120.0
DEFAULT_DURATION_S = 20.0
CHUNK_FRAMES = 8192  # frames of a built-in motion posed at once (bounds the rotation arrays)


@dataclass(frozen=True)
class Motion:
    """A subject's true Kinect v2 joints, ``positions (F, 25, 3)`` at ``rate_hz``.

    ``mapping`` says where each joint came from (BVH joint names, ``derived`` or
    ``built-in``), ``notes`` what was done to the source (skipped frames, units).
    """

    name: str
    rate_hz: float
    positions: np.ndarray
    mapping: dict[str, str] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        """Frames of the motion."""
        return len(self.positions)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame, s."""
        return (self.n_frames - 1) / self.rate_hz

    @property
    def times_s(self) -> np.ndarray:
        """Time of each frame, s, from 0."""
        return np.arange(self.n_frames) / self.rate_hz

    def sample(self, times_s: np.ndarray) -> np.ndarray:
        """Joints ``(T, 25, 3)`` at arbitrary times, linearly interpolated (clamped at the
        ends); at 120 Hz the error is a fraction of a millimetre."""
        x = np.clip(np.asarray(times_s, dtype=float) * self.rate_hz, 0, self.n_frames - 1)
        i = np.minimum(x.astype(int), max(self.n_frames - 2, 0))
        frac = (x - i)[:, None, None]
        upper = np.minimum(i + 1, self.n_frames - 1)
        return self.positions[i] * (1 - frac) + self.positions[upper] * frac


def torso_forward(positions: np.ndarray) -> np.ndarray:
    """Unit horizontal direction the torso faces, ``(..., 3)`` from ``(..., 25, 3)``: the
    normal of the shoulder and hip lines (left minus right, crossed with up)."""
    p = positions
    across = (p[..., _IDX["ShoulderLeft"], :] - p[..., _IDX["ShoulderRight"], :]
              + p[..., _IDX["HipLeft"], :] - p[..., _IDX["HipRight"], :])  # fmt: skip
    forward = np.cross(across, [0.0, 1.0, 0.0])
    forward[..., 1] = 0.0
    norm = np.linalg.norm(forward, axis=-1, keepdims=True)
    return forward / np.where(norm > 0, norm, 1.0)


def rotate_y(points: np.ndarray, radians: float) -> np.ndarray:
    """``points (..., 3)`` rotated about the vertical axis (a heading of h becomes h +
    radians, heading 0 facing +z)."""
    return points @ axis_rotation(1, np.array(radians)).T


def place(positions: np.ndarray) -> np.ndarray:
    """The motion on the floor (the lowest foot joint, ankle or foot, over all frames at
    y = 0, whatever height the file's root or floor had), centred (mean SpineBase over the
    frames at x = z = 0) and turned to face +z at the first frame."""
    centre = positions[:, SPINE_BASE].mean(axis=0)
    shift = np.array([centre[0], positions[:, FEET, 1].min(), centre[2]])
    forward = torso_forward(positions[0])
    return rotate_y(positions - shift, -np.arctan2(forward[0], forward[2]))


# ---------------------------------------------------------------------------------------
# BVH joint names -> Kinect v2


def _kinect_names(base: str) -> list[tuple[str, str | None]]:
    """The Kinect v2 joint name(s) of a side-less base name, with their side."""
    if base in _IDX:
        return [(base, None)]
    return [(f"{base}{side}", side) for side in SIDES]


def _fixed(
    names: Sequence[str], overrides: Mapping[str, Sequence[str]] | None
) -> dict[str, tuple[int, ...]]:
    """``overrides`` (Kinect joint -> BVH joint names) as indices into ``names``, checked."""
    index = {n: i for i, n in enumerate(names)}
    mapping: dict[str, tuple[int, ...]] = {}
    for joint, sources in (overrides or {}).items():
        if joint not in _IDX:
            raise KinlogError(f"joint mapping: {joint!r} is not a Kinect v2 joint")
        unknown = [s for s in sources if s not in index] or ([] if sources else ["(none)"])
        if unknown:
            raise KinlogError(f"joint mapping: {joint} names no BVH joint {unknown[0]!r} "
                              f"(BVH joints: {', '.join(names)})")  # fmt: skip
        mapping[joint] = tuple(index[s] for s in sources)
    return mapping


def missing_joints(mapping: Mapping[str, tuple[int, ...]]) -> list[str]:
    """The required Kinect v2 joints (hips, knees, ankles, shoulders, elbows, wrists, head,
    SpineBase) a mapping leaves empty."""
    return [j for j in JOINTS if not mapping.get(j) and _base(j) in REQUIRED]


def name_mapping(
    names: Sequence[str],
    depths: Sequence[int],
    overrides: Mapping[str, Sequence[str]] | None = None,
) -> tuple[dict[str, tuple[int, ...]], str | None]:
    """The Kinect v2 mapping of ``names`` by the first rig family (:mod:`kinlog.simulate.rigs`)
    that finds every required joint, and that family's name; when none does, the attempt
    missing the fewest joints and None."""
    fixed = _fixed(names, overrides)
    parsed = [side_and_part(n) for n in names]
    tries = []
    for family in families_for(names):
        mapping = _by_candidates(family.candidates, parsed, depths, fixed)
        if not missing_joints(mapping):
            return mapping, family.name
        tries.append(mapping)
    return min(tries, key=lambda m: len(missing_joints(m))), None


def map_joints(
    names: Sequence[str],
    depths: Sequence[int],
    overrides: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, tuple[int, ...]]:
    """For each Kinect v2 joint, the BVH joints (indices into ``names``) averaged into it;
    an empty tuple means "derive it" (see :func:`kinect_positions`).

    ``overrides`` (Kinect joint -> BVH joint names) win over the name rules of the rig
    families (:func:`name_mapping`). No two Kinect joints get the same sources from the
    rules, so a hand never sits on the wrist: a candidate that would repeat one is passed over.
    """
    return name_mapping(names, depths, overrides)[0]


def _by_candidates(candidates: Mapping[str, tuple[tuple[str, ...], ...]],
                   parsed: list[tuple[str | None, str]], depths: Sequence[int],
                   fixed: Mapping[str, tuple[int, ...]]) -> dict[str, tuple[int, ...]]:  # fmt: skip
    """One family's candidates applied in order, ``fixed`` joints kept."""
    mapping = dict(fixed)
    for base, options in candidates.items():
        for joint, side in _kinect_names(base):
            if joint not in mapping:
                taken = set(mapping.values())
                mapping[joint] = next((c for c in (_match(p, side, parsed, depths)
                                                   for p in options)
                                       if c and c not in taken), ())  # fmt: skip
    return {j: mapping.get(j, ()) for j in JOINTS}


def _match(patterns: tuple[str, ...], side: str | None, parsed: list[tuple[str | None, str]],
           depths: Sequence[int]) -> tuple[int, ...]:  # fmt: skip
    """Per pattern the deepest BVH joint of that side matching it; () unless all match."""
    chosen = []
    for pattern in patterns:
        matches = [i for i, (s, part) in enumerate(parsed)
                   if s == side and re.fullmatch(pattern, part)]  # fmt: skip
        if not matches:
            return ()
        chosen.append(max(matches, key=lambda i: (depths[i], -i)))
    return tuple(chosen)


# Kinect v2 proportions for derived joints (from the SDK's skeleton of a standing adult).
HAND_BEYOND_WRIST = 0.35  # wrist-to-hand as a share of elbow-to-wrist
TIP_BEYOND_HAND = 0.8  # hand-to-tip as a share of wrist-to-hand
THUMB_ALONG_HAND = 0.7  # thumb base along wrist-to-hand ...
THUMB_FORWARD_M = 0.035  # ... and this far in front of it (palms face the body)
SPINE_MID_SHARE = 0.55  # SpineMid along SpineBase-to-SpineShoulder
NECK_SHARE = 0.4  # Neck along SpineShoulder-to-Head
FOOT_FORWARD_M, FOOT_DOWN_M = 0.12, 0.05  # ball of the foot from the ankle

Getter = Callable[[str], np.ndarray]
# Derivation of a joint the BVH lacks, in dependency order: (get joint, forward, side).
_DERIVED: dict[str, Callable[[Getter, np.ndarray, str], np.ndarray]] = {
    "SpineShoulder": lambda j, f, s: 0.5 * (j("ShoulderLeft") + j("ShoulderRight")),
    "SpineMid": lambda j, f, s: (
        j("SpineBase") + SPINE_MID_SHARE * (j("SpineShoulder") - j("SpineBase"))
    ),
    "Neck": lambda j, f, s: j("SpineShoulder") + NECK_SHARE * (j("Head") - j("SpineShoulder")),
    "Hand": lambda j, f, s: j(f"Wrist{s}") + HAND_BEYOND_WRIST * (j(f"Wrist{s}") - j(f"Elbow{s}")),
    "HandTip": lambda j, f, s: j(f"Hand{s}") + TIP_BEYOND_HAND * (j(f"Hand{s}") - j(f"Wrist{s}")),
    "Thumb": lambda j, f, s: (
        j(f"Wrist{s}") + THUMB_ALONG_HAND * (j(f"Hand{s}") - j(f"Wrist{s}")) + THUMB_FORWARD_M * f
    ),
    "Foot": lambda j, f, s: j(f"Ankle{s}") + FOOT_FORWARD_M * f - [0.0, FOOT_DOWN_M, 0.0],
}


def kinect_positions(bvh: np.ndarray, mapping: Mapping[str, tuple[int, ...]]) -> np.ndarray:
    """Kinect v2 joints ``(F, 25, 3)`` from BVH joints ``(F, Jb, 3)``: mapped joints are the
    mean of their sources, the others derived from their neighbours."""
    out = np.full((len(bvh), len(JOINTS), 3), np.nan)
    for joint, sources in mapping.items():
        if sources:
            out[:, _IDX[joint]] = bvh[:, list(sources)].mean(axis=1)
    forward = torso_forward(out)

    def get(name: str) -> np.ndarray:
        return out[:, _IDX[name]]

    for base, derive in _DERIVED.items():
        for joint, side in _kinect_names(base):
            if not mapping[joint]:
                out[:, _IDX[joint]] = derive(get, forward, side or "")
    return out


def load_mapping(path: Path) -> dict[str, tuple[str, ...]]:
    """A joint mapping TOML: ``KinectJoint = "BvhJoint"`` or ``= ["A", "B"]`` (averaged),
    at top level or under ``[mapping]``."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise KinlogError(f"{path}: cannot read joint mapping: {err}") from err
    doc = doc.get("mapping", doc)
    out = {}
    for joint, value in doc.items():
        sources = [value] if isinstance(value, str) else value
        if not isinstance(sources, list) or not all(isinstance(s, str) for s in sources):
            raise KinlogError(f"{path}: {joint} must be a BVH joint name or a list of names")
        out[joint] = tuple(sources)
    return out


def bvh_motion(path: Path, units: str | None = None,
               overrides: Mapping[str, Sequence[str]] | None = None,
               duration_s: float | None = None) -> Motion:  # fmt: skip
    """The Kinect v2 motion of a BVH file (see the module docstring); ``duration_s`` trims.

    Joints are mapped by name (the first rig family that finds them all), else by the
    skeleton's structure (:func:`kinlog.simulate.rigs.map_by_structure`, reported in the
    notes); ``overrides`` win over both. A leading reference pose is dropped."""
    with BvhReader(path, units=units) as reader:
        skeleton = reader.meta.skeleton
        depths = np.zeros(skeleton.n_joints, dtype=int)
        for parent, child in skeleton.bones:
            depths[child] = depths[parent] + 1
        names = skeleton.joints
        batches = reader.batches()
        first = next(batches, None)  # read before mapping: units and frames for the structure
        head = [] if first is None else [positions_array(first).astype(np.float64)]
        try:
            mapping, family = name_mapping(names, depths.tolist(), overrides)
            if missing_joints(mapping):
                mapping, how = _structure_mapping(reader, names, _fixed(names, overrides),
                                                  head[0] if head else None)  # fmt: skip
            else:
                how = f"mapped by name ({family} rig)"
        except KinlogError as err:
            raise KinlogError(f"{path}: {err}") from err
        chunks = [kinect_positions(p, mapping) for p in head]
        chunks += [kinect_positions(positions_array(b).astype(np.float64), mapping)
                   for b in batches]  # fmt: skip
        rate, notes = float(reader.meta.rate_hz or DEFAULT_RATE_HZ), list(reader.report.notes)
        skip = int(reader.leading_tpose)
    notes.append(how)
    positions = np.concatenate(chunks)[skip:] if chunks else np.zeros((0, len(JOINTS), 3))
    if skip:
        notes.append("skipped frame 0, a reference pose")
    if duration_s is not None:
        positions = positions[: int(duration_s * rate) + 1]
    if len(positions) < 2:
        raise KinlogError(f"{path}: fewer than two frames of motion")
    sources = {j: "+".join(names[i] for i in s) if s else "derived" for j, s in mapping.items()}
    return Motion(path.stem, rate, place(positions), sources, tuple(notes))


def _structure_mapping(
    reader: BvhReader,
    names: Sequence[str],
    fixed: Mapping[str, tuple[int, ...]],
    frames: np.ndarray | None,
) -> tuple[dict[str, tuple[int, ...]], str]:
    """The mapping of a skeleton no rig family names, by its structure, ``fixed`` joints
    (the user's mapping) kept; and the note saying what was mapped to what."""
    joints = reader.hierarchy.joints
    rest = reader.hierarchy.rest_positions() * reader.scale
    try:
        found = map_by_structure(reader.hierarchy.parents, rest,
                                 [j.end_site for j in joints], frames)  # fmt: skip
    except StructureError as err:
        missing = missing_joints(_by_candidates(GENERIC, [side_and_part(n) for n in names],
                                                [0] * len(names), fixed))  # fmt: skip
        raise KinlogError(f"cannot map Kinect v2 joint(s) {', '.join(missing)} from the BVH "
                          f"joint names, nor by structure ({err}); name them in a --mapping "
                          "TOML (KinectJoint = \"BvhJoint\")") from err  # fmt: skip
    mapping = {j: fixed.get(j, found.mapping.get(j, ())) for j in JOINTS}
    if missing := missing_joints(mapping):
        raise KinlogError(f"cannot map Kinect v2 joint(s) {', '.join(missing)} from the BVH "
                          "joint names, nor by structure; name them in a --mapping TOML "
                          "(KinectJoint = \"BvhJoint\")")  # fmt: skip
    listed = ", ".join(f"{j}={'+'.join(names[i] for i in s)}" for j, s in mapping.items() if s)
    return mapping, f"mapped by structure: {listed} (left/right from {found.forward_from})"


def _base(joint: str) -> str:
    return joint.removesuffix("Left").removesuffix("Right")


# ---------------------------------------------------------------------------------------
# Built-in motions

# A standing adult (1.75 m) in the body frame: x to the left, y up, z forward, floor at 0.
# The right side mirrors the left.
_REST_LEFT = {
    "SpineBase": (0.0, 0.95, 0.0), "SpineMid": (0.0, 1.21, -0.02),
    "SpineShoulder": (0.0, 1.44, -0.03), "Neck": (0.0, 1.51, -0.02), "Head": (0.0, 1.63, 0.0),
    "ShoulderLeft": (0.18, 1.41, -0.03), "ElbowLeft": (0.22, 1.12, -0.05),
    "WristLeft": (0.245, 0.88, -0.02), "HandLeft": (0.25, 0.80, -0.01),
    "HandTipLeft": (0.255, 0.71, 0.0), "ThumbLeft": (0.23, 0.82, 0.04),
    "HipLeft": (0.08, 0.91, 0.0), "KneeLeft": (0.09, 0.50, 0.02),
    "AnkleLeft": (0.09, 0.09, -0.02), "FootLeft": (0.09, 0.03, 0.11),
}  # fmt: skip


def rest_pose() -> np.ndarray:
    """``(25, 3)`` the built-in skeleton standing, body frame, floor at y = 0."""
    pose = np.zeros((len(JOINTS), 3))
    for name, (x, y, z) in _REST_LEFT.items():
        pose[_IDX[name]] = (x, y, z)
        if "Left" in name:
            pose[_IDX[name.replace("Left", "Right")]] = (-x, y, z)
    return pose


def _tree_order() -> tuple[list[int], list[int]]:
    """Kinect v2 joints with parents first (the SDK order is not), and each one's parent
    as a position in that order."""
    parent = {child: par for par, child in KINECT_V2.bones}
    order = [SPINE_BASE]
    for j in order:
        order += [c for c in range(len(JOINTS)) if parent.get(c) == j]
    return order, [order.index(parent[j]) if j in parent else -1 for j in order]


_ORDER, _ORDER_PARENTS = _tree_order()


@dataclass
class Drive:
    """One chunk of a built-in motion in joint space: heading (rad, 0 facing +z), root
    position on the floor plane (x, z), and local joint rotations ``(F, 3, 3)`` by name."""

    heading: np.ndarray
    root_xz: np.ndarray
    rotations: dict[str, np.ndarray]


def _pose(drive: Drive) -> np.ndarray:
    """Joints ``(F, 25, 3)`` of a drive by forward kinematics on the rest skeleton, shifted
    up or down per frame so the lowest foot joint stays at its standing height."""
    rest = rest_pose()
    n = len(drive.heading)
    root = np.zeros((n, 3))
    root[:, [0, 2]] = drive.root_xz
    root[:, 1] = rest[SPINE_BASE, 1]
    rotations = dict(drive.rotations)
    rotations["SpineBase"] = axis_rotation(1, drive.heading) @ rotations.get("SpineBase", np.eye(3))
    translations = [root if p < 0 else rest[j] - rest[_ORDER[p]] for j, p in
                    zip(_ORDER, _ORDER_PARENTS, strict=True)]  # fmt: skip
    local = [rotations.get(JOINTS[j]) for j in _ORDER]
    ordered, _ = forward_kinematics(_ORDER_PARENTS, translations, local, n)
    positions = np.empty_like(ordered)
    positions[:, _ORDER] = ordered
    lowest = positions[:, FEET, 1].min(axis=1)
    positions[..., 1] += (rest[FEET, 1].min() - lowest)[:, None]
    return positions


def _r(axis: int, degrees: np.ndarray) -> np.ndarray:
    return axis_rotation(axis, np.radians(degrees))


@dataclass(frozen=True)
class Tempo:
    """A seeded, smooth time warp (speeds up and slows down by up to about 20 %) and a slow
    heading sway, so a built-in motion never repeats exactly."""

    omegas: np.ndarray
    phases: np.ndarray
    sway_phase: float

    @classmethod
    def seeded(cls, seed: int) -> Tempo:
        """Three warp components of 0.05-0.3 Hz with random phases."""
        rng = np.random.default_rng([seed, 0x6D6F74])
        return cls(2 * np.pi * rng.uniform(0.05, 0.3, 3), rng.uniform(0, 2 * np.pi, 3),
                   float(rng.uniform(0, 2 * np.pi)))  # fmt: skip

    def warp(self, t: np.ndarray) -> np.ndarray:
        """Warped time: its rate stays within 1 +- 0.21, so it always advances."""
        terms = np.sin(t[:, None] * self.omegas + self.phases) * (0.07 / self.omegas)
        return t + terms.sum(axis=1)

    def sway(self, t: np.ndarray, degrees: float = 20.0, period_s: float = 17.0) -> np.ndarray:
        """A slow heading sway, radians: the subject turns a little to either side."""
        return np.radians(degrees) * np.sin(2 * np.pi * t / period_s + self.sway_phase)


def _plateau(u: np.ndarray, ramp: float = 1 / 3) -> np.ndarray:
    """0 -> 1 -> hold -> 0 over u in [0, 1], smooth (smoothstep ramps of ``ramp`` each)."""
    s = np.clip((0.5 - np.abs(u - 0.5)) / ramp, 0.0, 1.0)
    return s * s * (3 - 2 * s)


def _arm(flex: np.ndarray, adduct: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Shoulder rotation: about the arm's long axis (``twist``), then forward flexion, then
    horizontal adduction about the vertical (degrees; signs as for the left arm)."""
    return _r(1, adduct) @ _r(0, -flex) @ _r(1, twist)


def _walk_circle(t: np.ndarray, tempo: Tempo) -> Drive:
    """Walking at 1.1 m/s around a circle of 1 m radius, legs and arms swinging."""
    radius, stride = 1.0, 1.3
    distance = 1.1 * tempo.warp(t)
    around = distance / radius
    phase = 2 * np.pi * distance / stride
    swing = np.sin(phase)
    knee = [5 + 55 * np.maximum(0, np.cos(phase)) ** 2, 5 + 55 * np.maximum(0, -np.cos(phase)) ** 2]
    rotations = {"SpineMid": _r(1, 5 * swing)}
    for k, side in enumerate(SIDES):
        sign = 1 - 2 * k  # +1 left, -1 right
        rotations |= {f"Hip{side}": _r(0, -22 * sign * swing), f"Knee{side}": _r(0, knee[k]),
                      f"Shoulder{side}": _r(0, 16 * sign * swing),
                      f"Elbow{side}": _r(0, -(20 - 10 * sign * swing))}  # fmt: skip
    root = radius * np.stack([np.sin(around), np.cos(around)], axis=1)
    return Drive(around + np.pi / 2, root, rotations)


def _spin(t: np.ndarray, tempo: Tempo) -> Drive:
    """Turning in place, one turn in 3 s, arms out to the sides, stepping round."""
    warped = tempo.warp(t)
    step = np.sin(2 * np.pi * 1.2 * warped)
    rotations: dict[str, np.ndarray] = {}
    for k, side in enumerate(SIDES):
        sign = 1 - 2 * k
        lift = 12 * np.maximum(0, sign * step)
        rotations |= {f"Shoulder{side}": _r(2, 35.0 * sign * np.ones_like(t)),
                      f"Elbow{side}": _r(0, -30 * np.ones_like(t)),
                      f"Hip{side}": _r(0, -lift), f"Knee{side}": _r(0, 2 * lift)}  # fmt: skip
    return Drive(2 * np.pi * warped / 3.0, np.zeros((len(t), 2)), rotations)


def _cross_arms(t: np.ndarray, tempo: Tempo) -> Drive:
    """Crossing the forearms in front of the chest and letting them down, every 5 s."""
    e = _plateau((tempo.warp(t) / 5.0) % 1.0)
    rotations: dict[str, np.ndarray] = {}
    for k, side in enumerate(SIDES):
        sign = 1 - 2 * k
        rotations |= {f"Shoulder{side}": _arm((42 - 12 * k) * e, np.zeros_like(e), -80 * sign * e),
                      f"Elbow{side}": _r(0, -95 * e)}  # fmt: skip
    return Drive(tempo.sway(t, 25.0), np.zeros((len(t), 2)), rotations)


def _kick(t: np.ndarray, tempo: Tempo) -> Drive:
    """Front kicks, legs alternating every 2.4 s: chamber, extend to waist height, return."""
    warped = tempo.warp(t)
    u = (warped % 2.4) / 0.9
    active = u < 1
    kicking_left = (warped // 2.4) % 2 == 0
    hip = np.where(active, 75 * np.sin(np.pi * np.minimum(u, 1)), 0)
    knee = 8 + np.where(active, 87 * np.sin(2 * np.pi * np.minimum(u, 1)) ** 2, 0)
    rotations = {"SpineMid": _r(0, -8 * hip / 75)}
    for k, side in enumerate(SIDES):
        mine = kicking_left if k == 0 else ~kicking_left
        rotations |= {f"Hip{side}": _r(0, -np.where(mine, hip, 0)),
                      f"Knee{side}": _r(0, np.where(mine, knee, 8.0)),
                      f"Shoulder{side}": _r(0, -25 * np.ones_like(t)),
                      f"Elbow{side}": _r(0, -90 * np.ones_like(t))}  # fmt: skip
    return Drive(tempo.sway(t), np.zeros((len(t), 2)), rotations)


def _punch(t: np.ndarray, tempo: Tempo) -> Drive:
    """Straight punches from a guard, arms alternating every 0.8 s, the torso turning in."""
    warped = tempo.warp(t)
    u = (warped % 0.8) / 0.45
    p = np.where(u < 1, np.sin(np.pi * np.minimum(u, 1)) ** 2, 0)
    punching_left = (warped // 0.8) % 2 == 0
    twist = np.where(punching_left, -15 * p, 15 * p)
    rotations = {"SpineMid": _r(1, twist) @ _r(0, 5 * np.ones_like(t))}
    for k, side in enumerate(SIDES):
        sign = 1 - 2 * k
        q = np.where(punching_left if k == 0 else ~punching_left, p, 0)
        rotations |= {f"Shoulder{side}": _arm(30 + 58 * q, -12 * sign * q, -25 * sign * (1 - q)),
                      f"Elbow{side}": _r(0, -(120 - 112 * q)),
                      f"Knee{side}": _r(0, 10 * np.ones_like(t))}  # fmt: skip
    return Drive(tempo.sway(t), np.zeros((len(t), 2)), rotations)


BUILTIN_MOTIONS: dict[str, Callable[[np.ndarray, Tempo], Drive]] = {
    "walk_circle": _walk_circle,
    "spin": _spin,
    "cross_arms": _cross_arms,
    "kick": _kick,
    "punch": _punch,
}
"""The built-in motions by name; each one's docstring says what it does."""


def builtin_motion(name: str, duration_s: float = DEFAULT_DURATION_S, seed: int = 0,
                   rate_hz: float = DEFAULT_RATE_HZ) -> Motion:  # fmt: skip
    """A built-in motion of ``duration_s`` at ``rate_hz``, placed like any motion."""
    if name not in BUILTIN_MOTIONS:
        raise KinlogError(f"unknown motion {name!r}; built in: {', '.join(BUILTIN_MOTIONS)}")
    if not duration_s > 0:
        raise KinlogError(f"duration must be positive, got {duration_s:g} s")
    tempo = Tempo.seeded(seed)
    t = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    positions = np.concatenate([_pose(BUILTIN_MOTIONS[name](t[i : i + CHUNK_FRAMES], tempo))
                                for i in range(0, len(t), CHUNK_FRAMES)])  # fmt: skip
    mapping = dict.fromkeys(JOINTS, "built-in")
    return Motion(name, rate_hz, place(positions), mapping, (f"built-in, seed {seed}",))


def load_motion(spec: str, duration_s: float | None = None, seed: int = 0,
                units: str | None = None, mapping: Path | None = None) -> Motion:  # fmt: skip
    """A built-in motion by name, or a BVH file by path (``units``, ``mapping`` apply)."""
    if spec in BUILTIN_MOTIONS:
        return builtin_motion(spec, DEFAULT_DURATION_S if duration_s is None else duration_s,
                              seed)  # fmt: skip
    path = Path(spec)
    if not path.is_file():
        raise KinlogError(f"motion {spec!r} is neither a built-in motion "
                          f"({', '.join(BUILTIN_MOTIONS)}) nor a file")  # fmt: skip
    return bvh_motion(path, units, load_mapping(mapping) if mapping else None, duration_s)
