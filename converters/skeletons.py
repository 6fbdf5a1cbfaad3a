"""Skeleton models as data: joint names, bones, left/right pairs and evaluation subsets.

A model is plain data so that fusion (which takes index arrays, never these objects) and the
Rerun logger (which turns bones into an annotation context) read the same definition. Joint
order is the SDK's order, so a joint's index in a file is its index here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SkeletonModel:
    """A named joint set with its bones and the index sets fusion and evaluation need.

    ``left_right`` pairs (left index, right index) let fusion relabel a mirrored skeleton;
    ``torso`` lists the joints that define the body's facing (shoulders, hips); ``evaluation``
    is the joint subset errors are averaged over (the paper's 16 for Kinect v2).
    """

    name: str
    joints: tuple[str, ...]
    bones: tuple[tuple[int, int], ...]
    left_right: tuple[tuple[int, int], ...] = ()
    torso: tuple[int, ...] = ()
    evaluation: tuple[int, ...] = ()
    aliases: dict[str, str] = field(default_factory=dict)

    @property
    def n_joints(self) -> int:
        """Number of joints, the J of every (rows, J, 3) array of this model."""
        return len(self.joints)

    def index(self, name: str) -> int:
        """Index of a joint by name, accepting the model's documented aliases."""
        canonical = self.aliases.get(name, name)
        try:
            return self.joints.index(canonical)
        except ValueError:
            raise KeyError(f"skeleton {self.name!r} has no joint {name!r}") from None

    def bone_names(self) -> list[tuple[str, str]]:
        """Bones as pairs of joint names, the form written into file metadata."""
        return [(self.joints[a], self.joints[b]) for a, b in self.bones]


def _build(
    name: str,
    joints: list[str],
    bones: list[tuple[str, str]],
    torso: list[str],
    evaluation_excluded: list[str],
    aliases: dict[str, str] | None = None,
    left: str = "Left",
    right: str = "Right",
) -> SkeletonModel:
    """Make a model from names; left/right pairs are found by the ``left``/``right`` spelling."""
    idx = {j: i for i, j in enumerate(joints)}
    pairs = tuple(
        (i, idx[j.replace(left, right)])
        for i, j in enumerate(joints)
        if left in j and j.replace(left, right) in idx
    )
    return SkeletonModel(
        name=name,
        joints=tuple(joints),
        bones=tuple((idx[a], idx[b]) for a, b in bones),
        left_right=pairs,
        torso=tuple(idx[j] for j in torso),
        evaluation=tuple(i for i, j in enumerate(joints) if j not in evaluation_excluded),
        aliases=aliases or {},
    )


def _both_sides(bones: list[tuple[str, str]], left: str, right: str) -> list[tuple[str, str]]:
    """The left-side bones as given plus their mirror images on the right side."""
    mirrored = [(a.replace(left, right), b.replace(left, right)) for a, b in bones]
    return bones + [bone for bone in mirrored if bone not in bones]


_KINECT_V2_JOINTS = [
    "SpineBase", "SpineMid", "Neck", "Head",
    "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight",
    "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
    "HipRight", "KneeRight", "AnkleRight", "FootRight",
    "SpineShoulder", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight",
]  # fmt: skip

_KINECT_V2_BONES = _both_sides(
    [
        ("SpineBase", "SpineMid"), ("SpineMid", "SpineShoulder"), ("SpineShoulder", "Neck"),
        ("Neck", "Head"),
        ("SpineShoulder", "ShoulderLeft"), ("ShoulderLeft", "ElbowLeft"),
        ("ElbowLeft", "WristLeft"), ("WristLeft", "HandLeft"), ("HandLeft", "HandTipLeft"),
        ("WristLeft", "ThumbLeft"),
        ("SpineBase", "HipLeft"), ("HipLeft", "KneeLeft"), ("KneeLeft", "AnkleLeft"),
        ("AnkleLeft", "FootLeft"),
    ],
    "Left", "Right",
)  # fmt: skip

KINECT_V2 = _build(
    "kinect_v2",
    _KINECT_V2_JOINTS,
    _KINECT_V2_BONES,
    torso=["ShoulderLeft", "ShoulderRight", "HipLeft", "HipRight"],
    # docs/method.md: the paper evaluates 16 joints, leaving out the head and the extremities.
    evaluation_excluded=[
        "Head", "HandLeft", "HandRight", "HandTipLeft", "ThumbLeft",
        "HandTipRight", "ThumbRight", "FootLeft", "FootRight",
    ],
)  # fmt: skip

_AZURE_JOINTS = [
    "PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK",
    "CLAVICLE_LEFT", "SHOULDER_LEFT", "ELBOW_LEFT", "WRIST_LEFT",
    "HAND_LEFT", "HANDTIP_LEFT", "THUMB_LEFT",
    "CLAVICLE_RIGHT", "SHOULDER_RIGHT", "ELBOW_RIGHT", "WRIST_RIGHT",
    "HAND_RIGHT", "HANDTIP_RIGHT", "THUMB_RIGHT",
    "HIP_LEFT", "KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT",
    "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT", "FOOT_RIGHT",
    "HEAD", "NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT",
]  # fmt: skip

# The k4abt joint hierarchy (Azure Kinect Body Tracking SDK, "Joint hierarchy" table).
_AZURE_BONES = _both_sides(
    [
        ("PELVIS", "SPINE_NAVEL"), ("SPINE_NAVEL", "SPINE_CHEST"), ("SPINE_CHEST", "NECK"),
        ("NECK", "HEAD"), ("HEAD", "NOSE"),
        ("SPINE_CHEST", "CLAVICLE_LEFT"), ("CLAVICLE_LEFT", "SHOULDER_LEFT"),
        ("SHOULDER_LEFT", "ELBOW_LEFT"), ("ELBOW_LEFT", "WRIST_LEFT"),
        ("WRIST_LEFT", "HAND_LEFT"), ("HAND_LEFT", "HANDTIP_LEFT"), ("WRIST_LEFT", "THUMB_LEFT"),
        ("PELVIS", "HIP_LEFT"), ("HIP_LEFT", "KNEE_LEFT"), ("KNEE_LEFT", "ANKLE_LEFT"),
        ("ANKLE_LEFT", "FOOT_LEFT"),
        ("NOSE", "EYE_LEFT"), ("EYE_LEFT", "EAR_LEFT"),
    ],
    "LEFT", "RIGHT",
)  # fmt: skip

AZURE_KINECT = _build(
    "azure_kinect",
    _AZURE_JOINTS,
    _AZURE_BONES,
    torso=["SHOULDER_LEFT", "SHOULDER_RIGHT", "HIP_LEFT", "HIP_RIGHT"],
    # The Kinect v2 evaluation subset, carried over through AZURE_TO_KINECT_V2.
    evaluation_excluded=[
        "HEAD", "NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT",
        "CLAVICLE_LEFT", "CLAVICLE_RIGHT", "HAND_LEFT", "HAND_RIGHT", "HANDTIP_LEFT",
        "THUMB_LEFT", "HANDTIP_RIGHT", "THUMB_RIGHT", "FOOT_LEFT", "FOOT_RIGHT",
    ],
    # The Body Tracking SDK's own enum and JSON dump spell the navel joint SPINE_NAVAL; the
    # CSV exports spell it SPINE_NAVEL. Both name the same joint.
    aliases={"SPINE_NAVAL": "SPINE_NAVEL"},
    left="LEFT",
    right="RIGHT",
)  # fmt: skip

# Azure k4abt joint feeding each Kinect v2 joint, in Kinect v2 order, so mixed rigs fuse.
# All are the same anatomical joint except SpineShoulder: Kinect v2 places it between the
# shoulders at the base of the neck, k4abt's SPINE_CHEST sits a few cm lower. It is the
# closest k4abt joint, and the offset is smaller than Kinect v2's own error at that joint.
AZURE_TO_KINECT_V2: dict[str, str] = {
    "SpineBase": "PELVIS", "SpineMid": "SPINE_NAVEL", "Neck": "NECK", "Head": "HEAD",
    "ShoulderLeft": "SHOULDER_LEFT", "ElbowLeft": "ELBOW_LEFT", "WristLeft": "WRIST_LEFT",
    "HandLeft": "HAND_LEFT", "ShoulderRight": "SHOULDER_RIGHT", "ElbowRight": "ELBOW_RIGHT",
    "WristRight": "WRIST_RIGHT", "HandRight": "HAND_RIGHT", "HipLeft": "HIP_LEFT",
    "KneeLeft": "KNEE_LEFT", "AnkleLeft": "ANKLE_LEFT", "FootLeft": "FOOT_LEFT",
    "HipRight": "HIP_RIGHT", "KneeRight": "KNEE_RIGHT", "AnkleRight": "ANKLE_RIGHT",
    "FootRight": "FOOT_RIGHT", "SpineShoulder": "SPINE_CHEST", "HandTipLeft": "HANDTIP_LEFT",
    "ThumbLeft": "THUMB_LEFT", "HandTipRight": "HANDTIP_RIGHT", "ThumbRight": "THUMB_RIGHT",
}  # fmt: skip

MODELS: dict[str, SkeletonModel] = {m.name: m for m in (KINECT_V2, AZURE_KINECT)}


def get_model(name: str) -> SkeletonModel:
    """The built-in model of that name; mocap marker sets are built from their files."""
    try:
        return MODELS[name]
    except KeyError:
        raise KeyError(f"unknown skeleton model {name!r}; known: {sorted(MODELS)}") from None


def model_from_names(name: str, joints: list[str], bones: list[tuple[str, str]]) -> SkeletonModel:
    """A model read back from file metadata (mocap marker sets carry their own names)."""
    if name in MODELS and list(MODELS[name].joints) == list(joints):
        return MODELS[name]
    idx = {j: i for i, j in enumerate(joints)}
    return SkeletonModel(name, tuple(joints), tuple((idx[a], idx[b]) for a, b in bones))


def joint_map(source: SkeletonModel, target: SkeletonModel) -> np.ndarray:
    """For each target joint, the source joint index that feeds it (identity or Azure->v2)."""
    if source.name == target.name:
        return np.arange(target.n_joints)
    if (source.name, target.name) == (AZURE_KINECT.name, KINECT_V2.name):
        return np.array([source.index(AZURE_TO_KINECT_V2[j]) for j in target.joints])
    raise KeyError(f"no joint map from {source.name!r} to {target.name!r}")
