"""Motion from any common rig: generated BVH files of one standard humanoid under each rig
family's names, units and conventions (iClone CC, DAZ/Poser Genesis 2 and 8, Mixamo,
MotionBuilder/HumanIK, CMU/cgspeed, 3ds Max Biped, Blender/Rigify, Truebones, Bandai-Namco),
and renamed skeletons for the structural fallback. Each file's true joint positions come
from a forward kinematics written here, independent of the converter."""

from __future__ import annotations

import dataclasses
import json
import random
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from converters.bvh import EXTENT_SHORT, STATURE_RANGE_M, UNITS, BvhReader
from converters.schema import positions_array
from converters.skeletons import KINECT_V2
from kinlog.cli.app import app
from kinlog.errors import KinlogError
from kinlog.simulate.motion import FEET, load_motion
from kinlog.simulate.rigs import map_by_structure, side_and_part

IDX = {name: i for i, name in enumerate(KINECT_V2.joints)}
SIDES = {"L": 1.0, "R": -1.0}
RATE_HZ = 60
FRAMES = 60

# The standard humanoid, T-pose, 1.75 m: role -> (parent role, position in m; x to its left,
# y up, z forward, floor at 0). "_S" roles exist per side (x mirrored); "_end" roles are
# End Sites.
_BODY = {
    "hips": (None, (0, 0.95, 0)), "spine": ("hips", (0, 1.07, -0.01)),
    "spine1": ("spine", (0, 1.22, -0.02)), "chest": ("spine1", (0, 1.36, -0.03)),
    "neck": ("chest", (0, 1.50, -0.03)), "head": ("neck", (0, 1.60, -0.01)),
    "head_end": ("head", (0, 1.75, 0)),
    "clav_S": ("chest", (0.03, 1.46, -0.03)), "shoulder_S": ("clav_S", (0.18, 1.46, -0.04)),
    "elbow_S": ("shoulder_S", (0.48, 1.46, -0.05)), "wrist_S": ("elbow_S", (0.73, 1.46, -0.04)),
    "mid1_S": ("wrist_S", (0.82, 1.46, -0.04)), "mid_end_S": ("mid1_S", (0.90, 1.46, -0.04)),
    "thumb1_S": ("wrist_S", (0.76, 1.45, 0.0)), "thumb_end_S": ("thumb1_S", (0.80, 1.45, 0.04)),
    "thigh_S": ("hips", (0.09, 0.91, 0)), "knee_S": ("thigh_S", (0.09, 0.50, 0.01)),
    "ankle_S": ("knee_S", (0.09, 0.08, -0.03)), "toe_S": ("ankle_S", (0.09, 0.02, 0.10)),
    "toe_end_S": ("toe_S", (0.09, 0.0, 0.17)),
}  # fmt: skip
ARM = ("elbow_S", "wrist_S", "mid1_S", "mid_end_S", "thumb1_S", "thumb_end_S")
# Kinect v2 joint -> the role it must come from (sided ones per side).
KINECT_ROLES = {"SpineBase": "hips", "Hip": "thigh_S", "Knee": "knee_S", "Ankle": "ankle_S",
                "Shoulder": "shoulder_S", "Elbow": "elbow_S", "Wrist": "wrist_S"}  # fmt: skip


@dataclass
class Rig:
    """A rig family's spelling of the standard humanoid. ``names``: role -> name template
    (``{S}`` L/R, ``{s}`` l/r, ``{Side}`` Left/Right); roles left out are dropped (their
    children hang from the nearest kept ancestor). ``inserts``: (name, parent, adopted
    roles, (from role, to role, share)) extra joints placed between two roles' positions.
    ``reparent``: role -> new parent role. ``foot``: the role Kinect's Foot comes from."""

    family: str
    names: dict[str, Name]
    unit: str
    inserts: list[tuple[Name, str | None, tuple[str, ...], tuple[str, str, float] | None]] = field(
        default_factory=list
    )
    reparent: dict[str, str] = field(default_factory=dict)
    stature: float = 1.75
    apose: bool = False  # arms 45 degrees down in the rest pose (Genesis 8)
    reference_frame: bool = False  # a leading zero-rotation frame (DAZ)
    root_displacement: bool = False  # root OFFSET holds the hip height, channels ~0 (iClone)
    root_offset_height: bool = False  # root OFFSET and channels both hold it (Mixamo, PyMO)
    six_channels: bool = False  # every joint with position channels too (game rigs)
    bent_rest: bool = False  # the rest pose's torso pitched forward 90 degrees
    foot: str = "toe_S"
    drop: tuple[str, ...] = ()  # roles left out, End Sites included
    static_root: bool = False  # a still root at the floor above the hips, which move (CC)


Name = str | dict[str, str]  # a template, or a name per side ("L", "R")


def sided(template: Name, side: str) -> str:
    """A name template for one side."""
    if isinstance(template, dict):
        return template[side]
    return template.format(S=side, s=side.lower(), Side="Left" if side == "L" else "Right")


@dataclass
class Joint:
    name: str
    role: str | None
    parent: int
    position: np.ndarray  # rest, m, world
    end_site: bool = False


def skeleton(rig: Rig) -> list[Joint]:
    """The rig's joints, parents first, with rest positions in metres."""
    scale = rig.stature / 1.75
    roles: dict[str, tuple[str | None, np.ndarray]] = {}
    for role, (parent, xyz) in _BODY.items():
        for side, sign in SIDES.items() if role.endswith("_S") else [("", 1.0)]:
            name = role.replace("_S", f"_{side}") if side else role
            par = parent.replace("_S", f"_{side}") if parent and side else parent
            roles[name] = (par, np.array(xyz) * [sign, 1, 1] * scale)
    for role, parent in rig.reparent.items():
        for side in ("L", "R") if role.endswith("_S") else ("",):
            name = role.replace("_S", f"_{side}") if side else role
            roles[name] = (parent.replace("_S", f"_{side}"), roles[name][1])
    if rig.apose:
        for side, sign in SIDES.items():
            pivot = roles[f"shoulder_{side}"][1]
            c, s = np.cos(np.radians(45)), np.sin(np.radians(45)) * sign
            turn = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # down and out
            for role in ARM:
                name = role.replace("_S", f"_{side}")
                roles[name] = (roles[name][0], pivot + turn @ (roles[name][1] - pivot))
    named = {}
    for role in roles:
        key = role[:-2] + "_S" if role[-2:] in ("_L", "_R") else role
        if key in rig.names:
            named[role] = (
                sided(rig.names[key], role[-1]) if key.endswith("_S") else str(rig.names[key])
            )
        elif key.endswith("_end") or key.endswith("_end_S"):
            named[role] = ""
    named = {r: n for r, n in named.items() if (r[:-2] + "_S" if r[-2:] in ("_L", "_R") else r)
             not in rig.drop}  # fmt: skip
    extra: dict[str, tuple[str | None, tuple[str, ...], np.ndarray]] = {}
    for name, parent, adopted, spec in rig.inserts:
        for side in ("L", "R") if isinstance(name, dict) or "{" in name else ("",):

            def r(role: str, side: str = side) -> str:
                return role.replace("_S", f"_{side}")

            if spec is None:  # at the origin (a floor-level root)
                position = np.zeros(3)
            else:
                a, b, t = spec
                position = (1 - t) * roles[r(a)][1] + t * roles[r(b)][1]
            extra[sided(name, side) if side else name] = (
                r(parent) if parent else None,
                tuple(r(x) for x in adopted),
                position,
            )
    # Parents: the nearest kept ancestor, or the insert that adopts the role.
    adopter = {role: n for n, (_, adopted, _) in extra.items() for role in adopted}

    def parent_of(role: str) -> str | None:
        if role in adopter:
            return adopter[role]
        parent = roles[role][0]
        while parent is not None and parent not in named:
            parent = roles[parent][0]
        return parent

    nodes = {role: (parent_of(role), roles[role][1], role) for role in named}
    nodes |= {n: (adopter.get(n, p), pos, None) for n, (p, _, pos) in extra.items()}
    if rig.bent_rest:
        pivot = roles["spine"][1]
        pitch = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # up turns forward
        above = set()
        for key in nodes:
            k = key
            while k is not None and k != "spine":
                k = nodes[k][0]
            if k == "spine" and key != "spine":
                above.add(key)
        nodes = {k: (p, pivot + pitch @ (pos - pivot) if k in above else pos, role)
                 for k, (p, pos, role) in nodes.items()}  # fmt: skip
    order: list[str] = []
    pending = [k for k, v in nodes.items() if v[0] is None]
    while pending:
        key = pending.pop(0)
        order.append(key)
        pending[:0] = [k for k, v in nodes.items() if v[0] == key]
    out: list[Joint] = []
    for key in order:
        parent, pos, role = nodes[key]
        name = named.get(key, key)
        end = role is not None and "_end" in role and not name
        out.append(Joint(name or f"{out[order.index(parent)].name}_end", role, order.index(parent)
                         if parent else -1, pos, end))  # fmt: skip
    return out


def rot(axis: int, degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i] = m[j, j] = c
    m[i, j], m[j, i] = -s, s
    return m


def angles(role: str | None, t: float, rig: Rig) -> tuple[float, float, float]:
    """Z, X, Y rotation of a role's joint at time t, degrees: a slow walk, arms down."""
    if role is None:
        return 0.0, 0.0, 0.0
    w = 2 * np.pi * t
    side = role[-1] if role[-2:] in ("_L", "_R") else ""
    sign = SIDES.get(side, 1.0)
    base = role[:-2] + "_S" if side else role
    down = 20.0 if rig.apose else 65.0
    table = {
        "hips": (0, 0, 8 * np.sin(w)),
        "spine": (0, (-90 if rig.bent_rest else 0) + 3 * np.sin(w), 4 * np.sin(w)),
        "chest": (0, 5 * np.sin(w), 0),
        "thigh_S": (0, -25 * sign * np.sin(w), 0),
        "knee_S": (0, 5 + 20 * (1 - np.cos(w + (0 if sign > 0 else np.pi))), 0),
        "ankle_S": (0, -4 * (1 + np.sin(w)), 0),  # toes up, never into the floor
        "shoulder_S": (-sign * (down + 5 * np.sin(w)), 20 * sign * np.sin(w), 0),
        "elbow_S": (0, 0, -sign * (20 + 15 * (1 + np.sin(w)))),
    }  # fmt: skip
    return table.get(base, (0.0, 0.0, 0.0))


def bvh_text(rig: Rig) -> tuple[str, np.ndarray, list[Joint]]:
    """The BVH text, the true joint positions ``(F, J, 3)`` in metres of its frames (the
    reference frame included) and the joints."""
    joints = skeleton(rig)
    unit = UNITS[rig.unit]
    mover = next(k for k, j in enumerate(joints) if j.role == "hips") if rig.static_root else 0
    hip_height = joints[mover].position[1]
    rows, truth = [], []
    times = [None] * rig.reference_frame + [k / RATE_HZ for k in range(FRAMES)]
    for t in times:
        values, glob, pos = [], [], []
        for k, j in enumerate(joints):
            if j.end_site:
                glob.append(glob[j.parent])
                offset = j.position - joints[j.parent].position
                pos.append(pos[j.parent] + glob[j.parent] @ offset)
                continue
            z, x, y = angles(j.role, t, rig) if t is not None else (0.0, 0.0, 0.0)
            local = rot(2, z) @ rot(0, x) @ rot(1, y)
            if j.parent < 0 and k != mover:  # a still root at the origin
                values += [0.0] * 6
                glob.append(np.eye(3))
                pos.append(np.zeros(3))
                continue
            if k == mover:
                w = 0.0 if t is None else 2 * np.pi * t
                bob = 0.01 * (1 - np.cos(2 * w))
                at = (np.array([0.05 * np.sin(w), hip_height + bob, 0.4 * t])
                      if t is not None else np.array([0.0, hip_height, 0.0]))  # fmt: skip
                channel = at - (j.position * [0, 1, 0] if rig.root_displacement else 0)
                values += [*(channel / unit), z, x, y]
                glob.append(local)
                pos.append(at)
                continue
            offset = j.position - joints[j.parent].position
            if rig.six_channels:
                values += list(offset / unit)
            values += [z, x, y]
            glob.append(glob[j.parent] @ local)
            pos.append(pos[j.parent] + glob[j.parent] @ offset)
        rows.append(" ".join(f"{v:.6f}" for v in values))
        truth.append(pos)
    lines = ["HIERARCHY"]

    def write(k: int, depth: int) -> None:
        j, pad = joints[k], "  " * depth
        if j.end_site:
            offset = (j.position - joints[j.parent].position) / unit
            lines.extend(
                [
                    f"{pad}End Site",
                    f"{pad}{{",
                    f"{pad}  OFFSET {' '.join(f'{v:.6f}' for v in offset)}",
                    f"{pad}}}",
                ]
            )
            return
        if k == mover or j.parent < 0:
            lift = rig.root_displacement or rig.root_offset_height or j.parent >= 0
            offset = (j.position * [0, 1, 0] if lift else np.zeros(3)) / unit
            channels = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
        else:
            offset = (j.position - joints[j.parent].position) / unit
            channels = (
                "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
                if rig.six_channels
                else "CHANNELS 3 Zrotation Xrotation Yrotation"
            )
        lines.extend([f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}", f"{pad}{{",
                      f"{pad}  OFFSET {' '.join(f'{v:.6f}' for v in offset)}",
                      f"{pad}  {channels}"])  # fmt: skip
        for c, child in enumerate(joints):
            if child.parent == k:
                write(c, depth + 1)
        lines.append(f"{pad}}}")

    write(0, 0)
    lines += ["MOTION", f"Frames: {len(rows)}", f"Frame Time: {1 / RATE_HZ:.7f}", *rows]
    return "\n".join(lines) + "\n", np.array(truth), joints


HUMANIK = {"hips": "Hips", "spine": "Spine", "spine1": "Spine1", "chest": "Spine2",
           "neck": "Neck", "head": "Head", "clav_S": "{Side}Shoulder", "shoulder_S": "{Side}Arm",
           "elbow_S": "{Side}ForeArm", "wrist_S": "{Side}Hand", "mid1_S": "{Side}HandMiddle1",
           "thumb1_S": "{Side}HandThumb1", "thigh_S": "{Side}UpLeg", "knee_S": "{Side}Leg",
           "ankle_S": "{Side}Foot", "toe_S": "{Side}ToeBase"}  # fmt: skip
DAZ2 = {"hips": "hip", "spine": "abdomen", "spine1": "abdomen2", "chest": "chest",
        "neck": "neck", "head": "head", "clav_S": "{s}Collar", "shoulder_S": "{s}Shldr",
        "elbow_S": "{s}ForeArm", "wrist_S": "{s}Hand", "mid1_S": "{s}Mid1",
        "thumb1_S": "{s}Thumb1", "thigh_S": "{s}Thigh", "knee_S": "{s}Shin",
        "ankle_S": "{s}Foot", "toe_S": "{s}Toe"}  # fmt: skip
DAZ8 = DAZ2 | {"spine": "abdomenLower", "spine1": "abdomenUpper", "chest": "chestLower",
               "neck": "neckLower", "shoulder_S": "{s}ShldrBend", "elbow_S": "{s}ForearmBend",
               "thigh_S": "{s}ThighBend"}  # fmt: skip
PELVIS = ("pelvis", "hips", ("thigh_L", "thigh_R"), ("hips", "hips", 0.0))


def between(name: str, a: str, b: str, t: float = 0.5):
    """An insert of ``name`` on the bone from role a to role b."""
    return (name, a, (b,), (a, b, t))


def twist_leaf(name: str, a: str, b: str, t: float = 0.3):
    """A leaf (twist bone) under role a, part way to role b."""
    return (name, a, (), (a, b, t))


RIGS = {
    "iclone": Rig("iClone Character Creator", {
        "hips": "CC_Base_Hip", "spine": "CC_Base_Waist", "spine1": "CC_Base_Spine01",
        "chest": "CC_Base_Spine02", "neck": "CC_Base_NeckTwist01", "head": "CC_Base_Head",
        "clav_S": "CC_Base_{S}_Clavicle", "shoulder_S": "CC_Base_{S}_Upperarm",
        "elbow_S": "CC_Base_{S}_Forearm", "wrist_S": "CC_Base_{S}_Hand",
        "mid1_S": "CC_Base_{S}_Mid1", "thumb1_S": "CC_Base_{S}_Thumb1",
        "thigh_S": "CC_Base_{S}_Thigh", "knee_S": "CC_Base_{S}_Calf",
        "ankle_S": "CC_Base_{S}_Foot", "toe_S": "CC_Base_{S}_ToeBase"}, "cm",
        inserts=[("CC_Base_Pelvis", "hips", ("thigh_L", "thigh_R"), ("hips", "hips", 0.0)),
                 between("CC_Base_NeckTwist02", "neck", "head"),
                 twist_leaf("CC_Base_{S}_ThighTwist01", "thigh_S", "knee_S"),
                 twist_leaf("CC_Base_{S}_UpperarmTwist01", "shoulder_S", "elbow_S"),
                 twist_leaf("CC_Base_{S}_ForearmTwist01", "elbow_S", "wrist_S")],
        root_displacement=True),
    "daz_genesis2": Rig("DAZ/Poser", DAZ2, "inch", inserts=[PELVIS], reference_frame=True),
    "daz_genesis8": Rig("DAZ/Poser", DAZ8, "cm", inserts=[
        PELVIS, between("chestUpper", "chest", "neck"), between("neckUpper", "neck", "head"),
        between("{s}ShldrTwist", "shoulder_S", "elbow_S"),
        between("{s}ForearmTwist", "elbow_S", "wrist_S"),
        between("{s}ThighTwist", "thigh_S", "knee_S"),
        between("{s}Metatarsals", "ankle_S", "toe_S")], apose=True, reference_frame=True),
    "mixamo": Rig("Mixamo", {k: f"mixamorig:{v}" for k, v in HUMANIK.items()}
                  | {"head_end": "mixamorig:HeadTop_End"}, "cm", root_offset_height=True),
    "humanik": Rig("MotionBuilder/HumanIK", HUMANIK, "cm"),
    "cmu": Rig("CMU/cgspeed", HUMANIK | {
        "spine": "LowerBack", "spine1": "Spine", "chest": "Spine1",
        "mid1_S": "{Side}FingerBase", "thumb1_S": "{S}Thumb"}, "cmu",
        inserts=[("{S}HipJoint", "hips", ("thigh_S",), ("hips", "hips", 0.0)),
                 between("Neck1", "neck", "head"),
                 between("{Side}HandIndex1", "mid1_S", "mid_end_S")]),
    "biped": Rig("3ds Max Biped", {
        "hips": "Bip01 Pelvis", "spine": "Bip01 Spine", "spine1": "Bip01 Spine1",
        "chest": "Bip01 Spine2", "neck": "Bip01 Neck", "head": "Bip01 Head",
        "clav_S": "Bip01 {S} Clavicle", "shoulder_S": "Bip01 {S} UpperArm",
        "elbow_S": "Bip01 {S} Forearm", "wrist_S": "Bip01 {S} Hand",
        "mid1_S": "Bip01 {S} Finger2", "thumb1_S": "Bip01 {S} Finger0",
        "thigh_S": "Bip01 {S} Thigh", "knee_S": "Bip01 {S} Calf", "ankle_S": "Bip01 {S} Foot",
        "toe_S": "Bip01 {S} Toe0"}, "inch",
        inserts=[("Bip01", None, ("hips",), ("hips", "hips", 0.0))],
        reparent={"thigh_S": "spine", "clav_S": "neck"}),
    "rigify": Rig("Blender/Rigify", {
        "hips": "DEF-spine", "spine": "DEF-spine.001", "spine1": "DEF-spine.002",
        "chest": "DEF-spine.003", "neck": "DEF-spine.004", "head": "DEF-spine.006",
        "clav_S": "DEF-shoulder.{S}", "shoulder_S": "DEF-upper_arm.{S}",
        "elbow_S": "DEF-forearm.{S}", "wrist_S": "DEF-hand.{S}",
        "mid1_S": "DEF-f_middle.01.{S}", "thumb1_S": "DEF-thumb.01.{S}",
        "thigh_S": "DEF-thigh.{S}", "knee_S": "DEF-shin.{S}", "ankle_S": "DEF-foot.{S}",
        "toe_S": "DEF-toe.{S}"}, "m",
        inserts=[between("DEF-spine.005", "neck", "head"),
                 between("DEF-upper_arm.{S}.001", "shoulder_S", "elbow_S"),
                 between("DEF-forearm.{S}.001", "elbow_S", "wrist_S"),
                 between("DEF-thigh.{S}.001", "thigh_S", "knee_S"),
                 between("DEF-shin.{S}.001", "knee_S", "ankle_S"),
                 twist_leaf("DEF-pelvis.{S}", "hips", "thigh_S", 0.5)]),
    "blender_suffix": Rig("generic", {
        "hips": "hips", "spine": "spine", "chest": "chest", "neck": "neck", "head": "head",
        "clav_S": "shoulder_{S}", "shoulder_S": "upper_arm_{S}", "elbow_S": "forearm_{S}",
        "wrist_S": "hand_{S}", "thigh_S": "thigh_{S}", "knee_S": "shin_{S}",
        "ankle_S": "foot_{S}", "toe_S": "toe_{S}"}, "m"),
    "truebones": Rig("MotionBuilder/HumanIK", HUMANIK | {"toe_end_S": "{Side}Toe_End"}, "inch",
                     six_channels=True),
    "bandai": Rig("generic", {
        "hips": "Hips", "spine": "Spine", "chest": "Chest", "neck": "Neck", "head": "Head",
        "clav_S": "Shoulder_{S}", "shoulder_S": "UpperArm_{S}", "elbow_S": "LowerArm_{S}",
        "wrist_S": "Hand_{S}", "thigh_S": "UpperLeg_{S}", "knee_S": "LowerLeg_{S}",
        "ankle_S": "Foot_{S}", "toe_S": "Toes_{S}"}, "cm", stature=1.97, bent_rest=True,
        root_offset_height=True),
}  # fmt: skip

RIGS["iclone_boneroot"] = dataclasses.replace(
    RIGS["iclone"], static_root=True,
    inserts=[("CC_Base_BoneRoot", None, ("hips",), None), *RIGS["iclone"].inserts])  # fmt: skip


def write_rig(tmp_path: Path, key: str, rig: Rig) -> tuple[Path, np.ndarray, list[Joint]]:
    text, truth, joints = bvh_text(rig)
    path = tmp_path / f"{key}.bvh"
    path.write_text(text)
    return path, truth, joints


def expected_sources(rig: Rig, joints: list[Joint]) -> dict[str, tuple[str, int]]:
    """Kinect joint -> (the BVH name it must come from, that joint's index)."""
    by_role = {j.role: (j.name, k) for k, j in enumerate(joints) if j.role}
    out = {}
    for kinect, role in KINECT_ROLES.items() | {("Foot", rig.foot)}:
        for side in ("L", "R") if role.endswith("_S") else ("",):
            name = f"{kinect}{'Left' if side == 'L' else 'Right'}" if side else kinect
            if role.replace("_S", f"_{side}") in by_role:
                out[name] = by_role[role.replace("_S", f"_{side}")]
    return out


def check_motion(motion, truth: np.ndarray, expected: dict[str, tuple[str, int]],
                 skip: int) -> None:  # fmt: skip
    """Mapped joints sit where the generated ones do, up to the one shift place() makes
    (the subject faces +z at the start, so place turns it by nothing): a side swap or a
    wrong unit cannot pass."""
    p = motion.positions
    diffs = np.stack([p[:, IDX[k]] - truth[skip:, j] for k, (_, j) in expected.items()])
    np.testing.assert_allclose(diffs - diffs[0, 0], 0, atol=2e-4)
    assert p[:, IDX["ShoulderLeft"], 0].mean() > p[:, IDX["ShoulderRight"], 0].mean()
    assert (p[:, IDX["FootLeft"], 2] > p[:, IDX["AnkleLeft"], 2]).mean() > 0.8  # toes forward


@pytest.mark.parametrize("key", sorted(RIGS))
def test_rig_family_simulates_without_a_mapping(tmp_path: Path, key: str) -> None:
    rig = RIGS[key]
    path, truth, joints = write_rig(tmp_path, key, rig)
    motion = load_motion(str(path))
    notes = " | ".join(motion.notes)
    assert f"mapped by name ({rig.family} rig)" in notes
    assert "outside" not in notes  # no height warning
    # Every Kinect joint mapped or derived; the ones the rig has from the right BVH joint.
    assert set(motion.mapping) == set(KINECT_V2.joints)
    expected = expected_sources(rig, joints)
    assert {k: motion.mapping[k] for k in expected} == {k: n for k, (n, _) in expected.items()}
    skip = int(rig.reference_frame)
    assert motion.n_frames == FRAMES
    assert ("skipped frame 0, a reference pose" in motion.notes) is rig.reference_frame
    check_motion(motion, truth, expected, skip)
    # Feet on the floor at their lowest; stature within 5 % of the generated one.
    p = motion.positions
    assert p[:, FEET, 1].min() == pytest.approx(0, abs=1e-9)
    assert p[..., 1].min() > -0.03
    # The converter's own output: the right unit, the feet on the file's floor (y = 0).
    with BvhReader(path) as reader:
        raw = np.concatenate([positions_array(b) for b in reader.batches()]).astype(float)
        assert reader.scale == UNITS[rig.unit]
        assert reader.leading_tpose is rig.reference_frame
    standing = np.ptp(raw[skip:, :, 1], axis=1).max()
    assert standing == pytest.approx(rig.stature, rel=0.05)
    assert abs(raw[skip:, :, 1].min()) < 0.03


def test_old_conventions_would_fail_here(tmp_path: Path) -> None:
    """The generated files do carry the troubles of the issue: without the displacement
    rule the iClone feet sink by the hip height; the Genesis 8 reference frame is an A-pose,
    no T-pose (only its zero rotations tell it); the Bandai rest pose is 1.1 m high."""
    iclone, _, _ = write_rig(tmp_path, "iclone", RIGS["iclone"])
    with BvhReader(iclone) as reader:
        list(reader.batches())
        assert any("added to the OFFSET" in n for n in reader.report.notes)
        hips = reader.hierarchy.joints[0].offset[1] * reader.scale
    assert hips == pytest.approx(0.95)
    daz, _, _ = write_rig(tmp_path, "daz", RIGS["daz_genesis8"])
    with BvhReader(daz) as reader:
        list(reader.batches())
        assert "frame 0 is a reference rest pose, not motion (kept)" in reader.report.notes
    bandai, _, _ = write_rig(tmp_path, "bandai", RIGS["bandai"])
    with BvhReader(bandai) as reader:
        rest = np.ptp(reader.hierarchy.rest_positions()[:, 1]) * 0.01
        list(reader.batches())
        assert rest < EXTENT_SHORT * STATURE_RANGE_M[0] and not 1.3 <= rest <= 1.9  # old range
        assert "most upright frame height 1.9" in reader.report.notes[0]


@pytest.mark.parametrize(
    ("name", "side", "part"),
    [("mixamorig:LeftUpLeg", "Left", "upleg"), ("CC_Base_L_Thigh", "Left", "thigh"),
     ("CC_Base_Spine01", None, "spine01"), ("lShldrBend", "Left", "shldrbend"),
     ("rForearmTwist", "Right", "forearmtwist"), ("Bip01 R Calf", "Right", "calf"),
     ("Bip01", None, ""), ("DEF-upper_arm.L.001", "Left", "upperarm001"),
     ("spine.004", None, "spine004"), ("thigh_R", "Right", "thigh"),
     ("UpperLeg_L", "Left", "upperleg"), ("LThumb", "Left", "thumb"),
     ("LowerBack", None, "lowerback"), ("abdomen", None, "abdomen")],
)  # fmt: skip
def test_side_and_part_of_each_family(name: str, side: str | None, part: str) -> None:
    assert side_and_part(name) == (side, part)


def renamed(rig: Rig, seed: int) -> Rig:
    """The rig with every joint given a random name (letters only: no rule knows them)."""
    rng = random.Random(seed)

    def new() -> str:
        return "x" + "".join(rng.choice("bcdfghjkmnpqvwxz") for _ in range(7))

    def each(template: Name, role: str | None) -> Name:
        sided_ = isinstance(template, dict) or "{" in template or bool(role and "_S" in role)
        return {"L": new(), "R": new()} if sided_ else new()

    names = {role: each(t, role) for role, t in rig.names.items()}
    inserts = [(each(n, None), *rest) for n, *rest in rig.inserts]
    return dataclasses.replace(rig, family="structure", names=names, inserts=inserts)


@pytest.mark.parametrize(("key", "seed", "no_toes"),
                         [("humanik", 1, False), ("daz_genesis8", 2, False),
                          ("iclone", 3, False), ("humanik", 4, True)])  # fmt: skip
def test_structural_fallback_maps_a_renamed_skeleton(tmp_path: Path, key: str, seed: int,
                                                     no_toes: bool) -> None:  # fmt: skip
    rig = renamed(RIGS[key], seed)
    if no_toes:  # legs end at the ankle: front and back from the way the knees bend
        rig.drop = ("toe_S", "toe_end_S")
    path, truth, joints = write_rig(tmp_path, f"renamed_{key}", rig)
    motion = load_motion(str(path))
    note = next(n for n in motion.notes if n.startswith("mapped by structure: "))
    expected = expected_sources(rig, joints)
    for side in ("Left", "Right"):  # the foot: the ankle's child (Genesis 8: Metatarsals)
        if f"Foot{side}" in expected:
            ankle = expected[f"Ankle{side}"][1]
            child = next(k for k, j in enumerate(joints) if j.parent == ankle)
            expected[f"Foot{side}"] = (joints[child].name, child)
    # SpineBase: the hips, or the legs' common joint where a pelvis joint carries them
    # (CC_Base_Pelvis, Genesis' pelvis, at the same place).
    legs_parent = joints[joints[expected["HipLeft"][1]].parent].name
    assert motion.mapping["SpineBase"] in (expected.pop("SpineBase")[0], legs_parent)
    for kinect, (name, _) in expected.items():
        assert motion.mapping[kinect] == name, kinect
        assert f"{kinect}={name}" in note
    assert ("knees bend" in note) is no_toes
    skip = int(rig.reference_frame)
    check = {k: v for k, v in expected.items() if not k.startswith("Foot")}
    p = motion.positions
    diffs = np.stack([p[:, IDX[k]] - truth[skip:, j] for k, (_, j) in check.items()])
    np.testing.assert_allclose(diffs - diffs[0, 0], 0, atol=2e-4)
    assert "outside" not in " ".join(motion.notes)


def test_mapping_file_overrides_the_structure(tmp_path: Path) -> None:
    rig = renamed(RIGS["humanik"], 5)
    path, _, joints = write_rig(tmp_path, "renamed", rig)
    by_role = {j.role: j.name for j in joints}
    toml = tmp_path / "map.toml"
    toml.write_text(f'KneeLeft = "{by_role["ankle_L"]}"\n')
    motion = load_motion(str(path), mapping=toml)
    assert motion.mapping["KneeLeft"] == by_role["ankle_L"]
    assert motion.mapping["KneeRight"] == by_role["knee_R"]
    assert any(n.startswith("mapped by structure") for n in motion.notes)


def test_not_a_body_says_so(tmp_path: Path) -> None:
    text = ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition Zposition\n"
            " JOINT b\n {\n  OFFSET 0 170 0\n  End Site\n  {\n   OFFSET 0 5 0\n  }\n }\n}\n"
            "MOTION\nFrames: 3\nFrame Time: 0.01\n0 0 0\n0 0 0\n0 0 0\n")  # fmt: skip
    path = tmp_path / "stick.bvh"
    path.write_text(text)
    with pytest.raises(KinlogError, match=r"cannot map Kinect v2 joint\(s\) .* nor by structure"):
        load_motion(str(path))


runner = CliRunner()


@pytest.mark.parametrize("key", ["daz_genesis2", "daz_genesis8", "iclone", "mixamo"])
def test_cli_simulates_the_issue_rigs(tmp_path: Path, key: str) -> None:
    path, _, _ = write_rig(tmp_path, key, RIGS[key])
    out = tmp_path / "session"
    result = runner.invoke(app, ["simulate", str(path), "-o", str(out), "--duration", "0.5",
                                 "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["sources"]
    truth = (out / "truth" / "simulation.toml").read_text()
    assert f"mapped by name ({RIGS[key].family} rig)" in truth


@pytest.mark.parametrize("name", ["npybvh_cmu_example.bvh", "pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh"])
def test_cli_simulates_the_shared_files(tmp_path: Path, shared_data: Path, name: str) -> None:
    out = tmp_path / "session"
    result = runner.invoke(app, ["simulate", str(shared_data / "bvh" / name), "-o", str(out),
                                 "--duration", "0.5", "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    truth = (out / "truth" / "simulation.toml").read_text()
    assert "mapped by name" in truth and "outside" not in truth


LIMBS = {f"{joint}{side}": f"{side}{bvh}" for side in ("Left", "Right") for joint, bvh in
         (("Hip", "UpLeg"), ("Knee", "Leg"), ("Ankle", "Foot"), ("Foot", "ToeBase"),
          ("Shoulder", "Arm"), ("Elbow", "ForeArm"), ("Wrist", "Hand"))}  # fmt: skip


@pytest.mark.parametrize("name", ["npybvh_cmu_example.bvh", "pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh"])
def test_structure_of_the_shared_files_finds_their_limbs(shared_data: Path, name: str) -> None:
    """Names aside, the structure alone finds the real files' limbs, sides and head."""
    with BvhReader(shared_data / "bvh" / name) as reader:
        frames = positions_array(next(reader.batches())).astype(float)
        h = reader.hierarchy
        found = map_by_structure(h.parents, h.rest_positions() * reader.scale,
                                 [j.end_site for j in h.joints], frames)  # fmt: skip
    names = [j.name for j in h.joints]
    got = {k: "+".join(names[i] for i in v) for k, v in found.mapping.items()}
    assert {k: got[k] for k in LIMBS} == LIMBS
    assert got["SpineBase"] == "Hips" and got["Head"] == "Head+Head_end"
    assert found.forward[2] > 0.99  # both files face +z in their rest pose
