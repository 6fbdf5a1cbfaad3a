"""BVH skeleton rigs: which BVH joint is which Kinect v2 joint, by name or by structure.

(Not to be confused with :mod:`kinlog.simulate.rig`, the arc of Kinects.)

**By name.** A BVH joint name is split into a side and a part (:func:`side_and_part`): a
namespace (``mixamorig:``) and a rig prefix (``CC_Base_``, ``Bip01``, ``DEF-``) are dropped,
then the side is read from ``Left``/``Right`` or ``L``/``R`` before or after the part
(``LeftUpLeg``, ``lShldr``, ``L_Thigh``, ``L Thigh``, ``thigh.L``, ``Hand_R``), and the part
is lower-cased without separators (a Rigify segment ``.001`` stays on the part). Each rig
family (:data:`FAMILIES`) has per Kinect v2 joint an ordered list of candidates in that part
vocabulary; a family whose signature matches some of the file's names is tried first, and
the first family that finds every required joint wins (the generic table last).

**By structure** (:func:`map_by_structure`), for a rig no family knows: from the rest pose
(y up), the two lowest leaves on different branches are the feet, their common ancestor the
pelvis, the highest leaf the head, and the two upper-body leaves reaching farthest out the
hands; along each chain the joints are picked by geometry (a hip is where the leg leaves the
midline, an ankle where the chain turns forward, a knee half-way down; a shoulder where the
arm leaves the torso, a wrist about a third of the stature beyond it). Left and right come
from the body's forward direction: the way the feet point in the rest pose, or else the way
the knees bend in the motion.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

Candidates = dict[str, tuple[tuple[str, ...], ...]]

# Per Kinect v2 joint (side-less for the paired ones), candidates in priority order. A
# candidate is a tuple of patterns whose matches are averaged; a pattern fullmatches a part
# (see side_and_part) and takes the deepest joint it matches (a thumb's tip rather than its
# base). This is the MotionBuilder/HumanIK vocabulary (CMU/cgspeed, Mixamo and Truebones
# files use it: LeftArm is the shoulder joint, LeftShoulder the clavicle) with generic
# spellings (l_knee, KneeRight, UpperLeg_L) after it.
GENERIC: Candidates = {
    "SpineBase": (("hips",), ("pelvis",), ("hip",), ("root",)),
    "Head": (("head", "head(top)?(end|nub)"), ("head",)),
    "Shoulder": (("arm",), ("upperarm",), ("shoulder",)),
    "Elbow": (("forearm",), ("lowerarm",), ("elbow",)),
    "Wrist": (("wrist",), ("hand",)),
    "Hand": (("handindex1",), ("handmiddle1",), ("handend",), ("hand",)),
    "HandTip": ((r"(hand)?(index|middle)\d*(end)?",), (r"(hand|finger)tip\w*",)),
    "Thumb": ((r"(hand)?thumb\d*(end)?",),),
    "Hip": (("upleg",), ("upperleg",), ("thigh",), ("hip",)),
    "Knee": (("leg",), ("lowerleg",), ("shin",), ("calf",), ("knee",)),
    "Ankle": (("foot",), ("ankle",)),
    "Foot": (("toebase",), ("toe",), ("toes",), ("ball",)),
    "Neck": (("neck1", "head"), ("neck", "head")),
    "SpineShoulder": (("spineshoulder",), ("neckbase",)),
    "SpineMid": (("spine", "spine1"), ("spine",), ("spine1",), ("abdomen",), ("chest",)),
}
REQUIRED = ("SpineBase", "Head", "Shoulder", "Elbow", "Wrist", "Hip", "Knee", "Ankle")
"""Kinect v2 joints (side-less) without which a motion is not a body; the rest can be
derived from their neighbours."""


@dataclass(frozen=True)
class RigFamily:
    """A rig family's naming: ``signature`` (searched in the raw BVH names) tells a file of
    the family, ``candidates`` replace the generic ones joint by joint."""

    name: str
    signature: str
    overrides: Candidates = field(default_factory=dict)

    @property
    def candidates(self) -> Candidates:
        """The generic table with this family's entries in place of the generic ones."""
        return {**GENERIC, **self.overrides}

    def matches(self, names: Sequence[str]) -> bool:
        """True when any of ``names`` carries the family's signature."""
        pattern = re.compile(self.signature)
        return any(pattern.search(n) for n in names)


_FINGERS_3 = {  # Hand and fingers as iClone and DAZ name them: Mid1..3, Index1..3, Thumb1..3
    "Hand": (("mid1",), ("index1",)),
    "HandTip": ((r"(mid|index)[123](end|nub)?",),),
    "Thumb": ((r"thumb[123](end|nub)?",),),
}

FAMILIES: tuple[RigFamily, ...] = (
    RigFamily(
        "iClone Character Creator",
        r"^CC_Base_",
        {
            "SpineBase": (("hip",), ("pelvis",)),
            "SpineMid": (("spine01",), ("waist",)),
            "Neck": (("necktwist02",), ("necktwist01",)),
            "Shoulder": (("upperarm",),),
            "Elbow": (("forearm",),),
            "Wrist": (("hand",),),
            "Hip": (("thigh",),),
            "Knee": (("calf",),),
            "Ankle": (("foot",),),
            "Foot": (("toebase",), ("toe",)),
            **_FINGERS_3,
        },
    ),
    RigFamily("Mixamo", r"^mixamorig\d*[:_]"),
    RigFamily(
        "3ds Max Biped",
        r"^Bip\d+( |_|$)",
        {
            "SpineBase": (("pelvis",), ("",)),
            "SpineMid": (("spine1",), ("spine",)),
            "Shoulder": (("upperarm",),),
            "Elbow": (("forearm",),),
            "Wrist": (("hand",),),
            "Hand": (("finger2",), ("finger1",)),
            "HandTip": ((r"finger2\d*(nub)?",), (r"finger1\d*(nub)?",)),
            "Thumb": ((r"finger0\d*(nub)?",),),
            "Hip": (("thigh",),),
            "Knee": (("calf",),),
            "Ankle": (("foot",),),
            "Foot": (("toe0",), ("toe",)),
        },
    ),
    RigFamily(
        "DAZ/Poser",
        r"^[lr](Shldr|Collar|Thigh|Shin|Fore[Aa]rm)|^abdomen",
        {
            "SpineBase": (("hip",), ("pelvis",)),
            "SpineMid": (
                ("chestlower",),
                ("chest",),
                ("abdomenupper",),
                ("abdomen2",),
                ("abdomen",),
            ),
            "Neck": (("necklower", "neckupper"), ("neck", "head")),
            "Shoulder": (("shldrbend",), ("shldr",), ("shoulder",)),
            "Elbow": (("forearmbend",), ("forearm",), ("elbow",)),
            "Wrist": (("hand",),),
            "Hip": (("thighbend",), ("thigh",)),
            "Knee": (("shin",), ("knee",)),
            "Ankle": (("foot",),),
            "Foot": (("toe",), ("metatarsals",)),
            **_FINGERS_3,
        },
    ),
    RigFamily(
        "Blender/Rigify",
        r"^(DEF|ORG|MCH)-|^spine\.\d{3}$|\.[LR](\.\d{3})?$",
        {
            "SpineBase": (("hips",), ("spine",), ("pelvis",)),
            "SpineMid": (("spine002",), ("spine001",), ("chest",), ("spine",)),
            "Neck": (("spine004",), ("neck",)),
            "Head": (("spine006", "spine006end"), ("spine006",), ("head", "headend"), ("head",)),
            "Shoulder": (("upperarm",),),
            "Elbow": (("forearm",),),
            "Wrist": (("hand",),),
            "Hand": (("fmiddle01",), ("findex01",)),
            "HandTip": ((r"f(middle|index)0[123](end)?",),),
            "Thumb": ((r"thumb0[123](end)?",),),
            "Hip": (("thigh",),),
            "Knee": (("shin",),),
            "Ankle": (("foot",),),
            "Foot": (("toe",),),
        },
    ),
    RigFamily("CMU/cgspeed", r"^(L|R)HipJoint$|^LowerBack$|^(Left|Right)FingerBase$"),
    RigFamily("MotionBuilder/HumanIK", r"^(Left|Right)(UpLeg|ForeArm)$"),
)
"""Rig families in the order they are tried when their signature matches. Truebones files
use the HumanIK names (or Biped's); Bandai-Namco's (UpperLeg_L, LowerArm_R) the generic."""

GENERIC_FAMILY = RigFamily("generic", r"")

_PREFIX = re.compile(r"^(CC_Base_|Bip\d+(?=[ _]|$)[ _]?|(DEF|ORG|MCH)-|mixamorig\d*_)")
_SEGMENT = re.compile(r"[._](?P<seg>\d{3})$")  # Rigify's upper_arm.L.001
_SIDE_PATTERNS = (
    re.compile(r"^(?P<side>left|right)[_ .-]?(?P<part>.+)$", re.IGNORECASE),  # LeftUpLeg
    re.compile(r"^(?P<side>[LRlr])(?P<part>[A-Z].*)$"),  # LHipJoint, lShldr (DAZ)
    re.compile(r"^(?P<side>[LRlr])[_ .-](?P<part>.+)$"),  # L_Knee, l_hip, L Thigh
    re.compile(r"^(?P<part>.+?)[_ .-]?(?P<side>left|right)$", re.IGNORECASE),  # KneeLeft
    re.compile(r"^(?P<part>.+?)[_ .-](?P<side>[LRlr])$"),  # knee_l, Hand.R, thigh.L
)


def side_and_part(name: str) -> tuple[str | None, str]:
    """``("Left" | "Right" | None, normalised part)`` of a BVH joint name (module doc)."""
    bare = _PREFIX.sub("", name.rsplit(":", 1)[-1])
    segment = ""
    if match := _SEGMENT.search(bare):
        bare, segment = bare[: match.start()], match["seg"]
    side, part = None, bare
    for pattern in _SIDE_PATTERNS:
        if match := pattern.match(bare):
            side = "Left" if match["side"][0] in "Ll" else "Right"
            part = match["part"]
            break
    return side, re.sub(r"[^a-z0-9]", "", part.lower()) + segment


def families_for(names: Sequence[str]) -> list[RigFamily]:
    """The families to try on ``names``: those whose signature matches, then the generic."""
    return [f for f in FAMILIES if f.matches(names)] + [GENERIC_FAMILY]


# ---------------------------------------------------------------------------------------
# By structure

# Shares of the stature (rest-pose height) used to pick joints along a chain.
HIP_OUT = 0.03  # a hip is the first leg joint this far from the pelvis, horizontally
SHOULDER_OUT = 0.07  # a shoulder the first arm joint this far from the spine, horizontally
WRIST_ALONG = 0.33  # the wrist this far along the arm from the shoulder (upper + forearm)
WRIST_WINDOW = (0.22, 0.45)  # ... give or take: where a branching joint (the hand) is sought
ELBOW_SHARE = 0.56  # the elbow this share of the way from shoulder to wrist
SPINE_MID_SHARE = 0.55  # SpineMid this share of the height from pelvis to the arms


@dataclass(frozen=True)
class Structure:
    """What :func:`map_by_structure` found: BVH joint indices per Kinect v2 joint (empty:
    derive it), the forward direction used for the sides and how it was found."""

    mapping: dict[str, tuple[int, ...]]
    forward: np.ndarray
    forward_from: str


class StructureError(ValueError):
    """The skeleton does not look like a humanoid: the message says what is missing."""


def _tree(parents: Sequence[int]) -> tuple[list[list[int]], list[list[int]]]:
    """Children of each joint, and each joint's path from its root (root first)."""
    children: list[list[int]] = [[] for _ in parents]
    paths: list[list[int]] = []
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
        paths.append([*paths[p], j] if p >= 0 else [j])
    return children, paths


def _lca(paths: list[list[int]], a: int, b: int) -> int:
    """Lowest common ancestor of joints a and b (-1 in different trees)."""
    common = -1
    for x, y in zip(paths[a], paths[b], strict=False):
        if x != y:
            break
        common = x
    return common


def _flat(v: np.ndarray) -> np.ndarray:
    """The horizontal part of ``v`` (y up)."""
    return v * np.array([1.0, 0.0, 1.0])


def _nearest(chain: list[int], value: np.ndarray, target: float) -> int | None:
    """The joint of ``chain`` whose ``value`` is nearest ``target`` (None if empty)."""
    return chain[int(np.argmin(np.abs(value - target)))] if chain else None


def map_by_structure(parents: Sequence[int], rest: np.ndarray, ends: Sequence[bool],
                     frames: np.ndarray | None = None) -> Structure:  # fmt: skip
    """Kinect v2 joints of an unknown humanoid from its topology and rest pose (module doc).

    ``rest`` ``(J, 3)`` and ``frames`` ``(F, J, 3)`` (some frames of the motion, for the
    knee-bend direction when the feet give none) in metres, y up; ``ends`` flags End Sites
    (the head is its last joint and End Site averaged, as by name). Hands, hand tips, thumbs
    and SpineShoulder are left to be derived. Raises :class:`StructureError`.
    """
    children, paths = _tree(parents)
    leaves = [j for j in range(len(parents)) if not children[j]]
    y = rest[:, 1]
    height = float(np.ptp(y))
    if height <= 0 or len(leaves) < 5:
        raise StructureError("fewer than five limb ends (two feet, two hands, a head)")
    by_height = sorted(leaves, key=lambda j: y[j])
    foot_a = by_height[0]
    # The other foot: the next lowest end whose branch parts from the first above the knees.
    foot_b = next((j for j in by_height[1:] if y[_lca(paths, j, foot_a)] - y[foot_a]
                   > 0.3 * height), None)  # fmt: skip
    if foot_b is None:
        raise StructureError("no two legs: no second low end branching off above the knees")
    pelvis = _lca(paths, foot_a, foot_b)
    head_leaf = by_height[-1]
    spine = paths[head_leaf][paths[head_leaf].index(_lca(paths, pelvis, head_leaf)) :]
    upper = [j for j in leaves if j != head_leaf and _lca(paths, j, head_leaf) in spine
             and _lca(paths, j, head_leaf) != spine[0]]  # fmt: skip
    if len(upper) < 2:
        raise StructureError("no two arms branching off the spine")
    midline = rest[pelvis]
    hand_a = max(upper, key=lambda j: np.linalg.norm(_flat(rest[j] - midline)))
    others = [j for j in upper if _lca(paths, j, hand_a) in spine]
    hand_b = max(others, key=lambda j: np.linalg.norm(_flat(rest[j] - rest[hand_a])),
                 default=None)  # fmt: skip
    if hand_b is None:
        raise StructureError("no second arm: the upper body's ends share one branch")
    legs = [_leg(paths[f][paths[f].index(pelvis) + 1:], rest, height, pelvis)
            for f in (foot_a, foot_b)]  # fmt: skip
    junctions = [_lca(paths, h, head_leaf) for h in (hand_a, hand_b)]
    arms = [_arm(paths[h][paths[h].index(k) + 1:], rest, height, k, children)
            for h, k in zip((hand_a, hand_b), junctions, strict=True)]  # fmt: skip
    forward, forward_from = _forward(legs, rest, frames, height)
    left = np.cross([0.0, 1.0, 0.0], forward)
    mapping: dict[str, tuple[int, ...]] = {}
    for limbs, root in ((legs, "Hip"), (arms, "Shoulder")):
        outward = [float(np.dot(rest[limb[root]] - midline, left)) for limb in limbs]
        order = (0, 1) if outward[0] >= outward[1] else (1, 0)
        for side, k in zip(("Left", "Right"), order, strict=True):
            mapping |= {f"{joint}{side}": (j,) if j is not None else ()
                        for joint, j in limbs[k].items()}  # fmt: skip
    arm_top = max(y[k] for k in junctions)
    above_arms = len(paths[head_leaf]) > 1 and y[paths[head_leaf][-2]] > arm_top
    head = (paths[head_leaf][-2], head_leaf) if ends[head_leaf] and above_arms else (head_leaf,)
    above = [j for j in spine if arm_top < y[j] < y[head[0]] and j not in head]
    trunk = [j for j in spine if y[pelvis] < y[j] < arm_top]
    spine_mid = _nearest(trunk, y[trunk], y[pelvis] + SPINE_MID_SHARE * (arm_top - y[pelvis]))
    neck = _nearest(above, y[above], 0.5 * (arm_top + y[head[0]]))
    mapping |= {"SpineBase": (pelvis,), "Head": head,
                "SpineMid": (spine_mid,) if spine_mid is not None else (),
                "Neck": (neck,) if neck is not None else ()}  # fmt: skip
    return Structure(mapping, forward, forward_from)


def _leg(chain: list[int], rest: np.ndarray, height: float, pelvis: int) -> dict[str, int | None]:
    """Hip, knee, ankle and foot along a leg's chain (pelvis excluded, foot end last)."""
    y = rest[:, 1]
    out = [j for j in chain if np.linalg.norm(_flat(rest[j] - rest[pelvis])) >= HIP_OUT * height]
    hip = out[0] if out else chain[0]
    below = chain[chain.index(hip) + 1 :]
    ankle = None
    for a, b in itertools.pairwise(below):
        step = rest[b] - rest[a]
        if y[hip] - y[a] > 0.3 * height and np.linalg.norm(_flat(step)) >= abs(step[1]):
            ankle = a
            break
    if ankle is None:
        ankle = min(below or [hip], key=lambda j: y[j])
    between = below[: below.index(ankle)] if ankle in below else []
    knee = _nearest(between, y[between], 0.5 * (y[hip] + y[ankle]))
    after = below[below.index(ankle) + 1 :] if ankle in below else []
    foot = next((j for j in after if np.linalg.norm(rest[j] - rest[ankle]) > 0.02 * height),
                None)  # fmt: skip
    return {"Hip": hip, "Knee": knee, "Ankle": ankle, "Foot": foot}


def _arm(chain: list[int], rest: np.ndarray, height: float, junction: int,
         children: list[list[int]]) -> dict[str, int | None]:  # fmt: skip
    """Shoulder, elbow and wrist along an arm's chain (from the joint after the spine
    ``junction`` to the hand's end). The wrist is the last joint about a third of the
    stature beyond the shoulder that branches (into fingers), else the nearest to it."""
    out = [
        j for j in chain if np.linalg.norm(_flat(rest[j] - rest[junction])) >= SHOULDER_OUT * height
    ]
    shoulder = out[0] if out else chain[0]
    beyond = chain[chain.index(shoulder) :]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(rest[beyond], axis=0),
                                                          axis=1))])  # fmt: skip
    window = [i for i, a in enumerate(arc) if WRIST_WINDOW[0] <= a / height <= WRIST_WINDOW[1]]
    branching = [i for i in window if len(children[beyond[i]]) >= 2]
    wrist_at = branching[-1] if branching else int(np.argmin(np.abs(arc - WRIST_ALONG * height)))
    elbow_at = (int(np.argmin(np.abs(arc[1:wrist_at] - ELBOW_SHARE * arc[wrist_at]))) + 1
                if wrist_at > 1 else None)  # fmt: skip
    return {"Shoulder": shoulder, "Elbow": beyond[elbow_at] if elbow_at else None,
            "Wrist": beyond[wrist_at]}  # fmt: skip


def _forward(legs: list[dict[str, int | None]], rest: np.ndarray, frames: np.ndarray | None,
             height: float) -> tuple[np.ndarray, str]:  # fmt: skip
    """The body's forward direction (unit, horizontal): where the feet point in the rest
    pose, else where the knees bend in ``frames``."""
    toes = [_flat(rest[leg["Foot"]] - rest[leg["Ankle"]]) for leg in legs
            if leg["Foot"] is not None and leg["Ankle"] is not None]  # fmt: skip
    direction = np.sum(toes, axis=0) if toes else np.zeros(3)
    how = "the feet's direction in the rest pose"
    if np.linalg.norm(direction) < 0.02 * height and frames is not None:
        limbs = [leg for leg in legs if None not in (leg["Knee"], leg["Hip"], leg["Ankle"])]
        bends = [_flat(frames[:, leg["Knee"]]
                       - 0.5 * (frames[:, leg["Hip"]] + frames[:, leg["Ankle"]]))
                 for leg in limbs]  # fmt: skip
        direction = np.sum([b.sum(axis=0) for b in bends], axis=0) if bends else direction
        how = "the way the knees bend"
    norm = np.linalg.norm(direction)
    if norm == 0:
        raise StructureError("cannot tell front from back: no feet and no knee bend")
    return direction / norm, how
