"""Motions: BVH joint names onto Kinect v2 (CMU/cgspeed, Mixamo, generic, overrides), derived
joints, floor/centre/facing placement, the shared BVH files and every built-in motion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from converters.skeletons import KINECT_V2
from kinlog.errors import KinlogError
from kinlog.simulate.motion import (
    BUILTIN_MOTIONS,
    FEET,
    HAND_BEYOND_WRIST,
    TIP_BEYOND_HAND,
    Motion,
    builtin_motion,
    kinect_positions,
    load_mapping,
    load_motion,
    map_joints,
    name_mapping,
    place,
    rotate_y,
    torso_forward,
)

IDX = {name: i for i, name in enumerate(KINECT_V2.joints)}

# The cgspeed CMU skeleton in file order, with each joint's depth in the tree.
CMU = [
    ("Hips", 0), ("LHipJoint", 1), ("LeftUpLeg", 2), ("LeftLeg", 3), ("LeftFoot", 4),
    ("LeftToeBase", 5), ("LeftToeBase_end", 6), ("RHipJoint", 1), ("RightUpLeg", 2),
    ("RightLeg", 3), ("RightFoot", 4), ("RightToeBase", 5), ("RightToeBase_end", 6),
    ("LowerBack", 1), ("Spine", 2), ("Spine1", 3), ("Neck", 4), ("Neck1", 5), ("Head", 6),
    ("Head_end", 7), ("LeftShoulder", 4), ("LeftArm", 5), ("LeftForeArm", 6), ("LeftHand", 7),
    ("LeftFingerBase", 8), ("LeftHandIndex1", 9), ("LeftHandIndex1_end", 10), ("LThumb", 8),
    ("LThumb_end", 9), ("RightShoulder", 4), ("RightArm", 5), ("RightForeArm", 6),
    ("RightHand", 7), ("RightFingerBase", 8), ("RightHandIndex1", 9),
    ("RightHandIndex1_end", 10), ("RThumb", 8), ("RThumb_end", 9),
]  # fmt: skip


def named(mapping: dict[str, tuple[int, ...]], names: list[str]) -> dict[str, list[str]]:
    return {k: [names[i] for i in v] for k, v in mapping.items()}


def test_cmu_names_map_to_kinect_v2() -> None:
    names, depths = [n for n, _ in CMU], [d for _, d in CMU]
    got = named(map_joints(names, depths), names)
    expected = {
        "SpineBase": ["Hips"], "SpineMid": ["Spine", "Spine1"], "Neck": ["Neck1", "Head"],
        "Head": ["Head", "Head_end"], "SpineShoulder": [],
        "ShoulderLeft": ["LeftArm"], "ElbowLeft": ["LeftForeArm"], "WristLeft": ["LeftHand"],
        "HandLeft": ["LeftHandIndex1"], "HandTipLeft": ["LeftHandIndex1_end"],
        "ThumbLeft": ["LThumb_end"], "ThumbRight": ["RThumb_end"],
        "HipLeft": ["LeftUpLeg"], "KneeLeft": ["LeftLeg"], "AnkleLeft": ["LeftFoot"],
        "FootLeft": ["LeftToeBase"], "HipRight": ["RightUpLeg"], "FootRight": ["RightToeBase"],
    }  # fmt: skip
    assert {k: got[k] for k in expected} == expected
    assert set(got) == set(KINECT_V2.joints)


def test_other_naming_schemes_and_overrides() -> None:
    mixamo = ["Hips", "Spine", "Spine1", "Spine2", "Neck", "Head", "HeadTop_End",
              "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftHandThumb1",
              "LeftHandThumb4", "LeftHandIndex1", "LeftHandIndex4", "LeftUpLeg", "LeftLeg",
              "LeftFoot", "LeftToeBase"]  # fmt: skip
    names = [f"mixamorig:{n}" for n in mixamo]
    depths = list(range(len(names)))  # a chain is enough to order the fingers
    got = named(map_joints(names, depths), mixamo)
    assert got["Head"] == ["Head", "HeadTop_End"] and got["Neck"] == ["Neck", "Head"]
    assert got["HandLeft"] == ["LeftHandIndex1"] and got["HandTipLeft"] == ["LeftHandIndex4"]
    assert got["ThumbLeft"] == ["LeftHandThumb4"] and got["ShoulderLeft"] == ["LeftArm"]
    generic = ["pelvis", "l_hip", "l_knee", "l_ankle", "KneeRight", "thigh.R", "Shoulder_L",
               "l_elbow", "l_wrist", "l_hand", "head"]  # fmt: skip
    got = named(map_joints(generic, [0] * len(generic)), generic)
    assert got["SpineBase"] == ["pelvis"] and got["KneeLeft"] == ["l_knee"]
    assert got["KneeRight"] == ["KneeRight"] and got["HipRight"] == ["thigh.R"]
    assert got["WristLeft"] == ["l_wrist"] and got["HandLeft"] == ["l_hand"]
    assert got["ShoulderLeft"] == ["Shoulder_L"] and got["SpineMid"] == []
    # A hand with no separate joint is derived, never put on the wrist.
    got = named(map_joints(["LeftHand"], [0]), ["LeftHand"])
    assert got["WristLeft"] == ["LeftHand"] and got["HandLeft"] == []
    over = map_joints(generic, [0] * len(generic), {"SpineMid": ["pelvis", "head"]})
    assert named(over, generic)["SpineMid"] == ["pelvis", "head"]
    with pytest.raises(KinlogError, match="'Spleen' is not a Kinect v2 joint"):
        map_joints(generic, [0] * len(generic), {"Spleen": ["pelvis"]})
    with pytest.raises(KinlogError, match="names no BVH joint 'Chest'"):
        map_joints(generic, [0] * len(generic), {"SpineMid": ["Chest"]})


def test_derived_joints_follow_kinect_proportions() -> None:
    names = ["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
             "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand",
             "Head"]  # fmt: skip
    mapping = map_joints(names, [0] * len(names))
    bvh = np.zeros((1, len(names), 3))
    for name, xyz in {"Hips": (0, 1, 0), "LeftUpLeg": (0.1, 0.95, 0), "RightUpLeg": (-0.1, 0.95, 0),
                      "LeftArm": (0.2, 1.45, 0), "RightArm": (-0.2, 1.45, 0),
                      "LeftForeArm": (0.2, 1.15, 0), "LeftHand": (0.2, 0.9, 0),
                      "LeftFoot": (0.1, 0.1, 0), "Head": (0, 1.7, 0)}.items():  # fmt: skip
        bvh[0, names.index(name)] = xyz
    kinect = kinect_positions(bvh, mapping)[0]
    np.testing.assert_allclose(kinect[IDX["SpineShoulder"]], [0, 1.45, 0])
    np.testing.assert_allclose(kinect[IDX["Neck"]], [0, 1.45 + 0.4 * 0.25, 0])
    np.testing.assert_allclose(kinect[IDX["SpineMid"]], [0, 1 + 0.55 * 0.45, 0])
    hand = np.array([0.2, 0.9 - HAND_BEYOND_WRIST * 0.25, 0])
    np.testing.assert_allclose(kinect[IDX["HandLeft"]], hand)
    np.testing.assert_allclose(kinect[IDX["HandTipLeft"]],
                               hand + TIP_BEYOND_HAND * (hand - [0.2, 0.9, 0]))  # fmt: skip
    assert kinect[IDX["ThumbLeft"], 2] > 0.03  # in front of the hand: the body faces +z
    assert kinect[IDX["FootLeft"], 2] > 0.1 and kinect[IDX["FootLeft"], 1] < 0.1
    assert np.isfinite(kinect).all()


def test_mapping_file_and_missing_joints(tmp_path: Path, shared_data: Path) -> None:
    path = tmp_path / "map.toml"
    path.write_text('[mapping]\nSpineMid = "Spine1"\nHead = ["Head", "Head_end"]\n')
    assert load_mapping(path) == {"SpineMid": ("Spine1",), "Head": ("Head", "Head_end")}
    cmu = shared_data / "bvh" / "npybvh_cmu_example.bvh"
    motion = load_motion(str(cmu), mapping=path)
    assert motion.mapping["SpineMid"] == "Spine1"
    path.write_text("SpineMid = 3\n")
    with pytest.raises(KinlogError, match="SpineMid must be a BVH joint name or a list"):
        load_mapping(path)
    bvh = tmp_path / "legs.bvh"
    bvh.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition "
                   "Zposition\n JOINT LeftUpLeg\n {\n  OFFSET 10 -90 0\n }\n}\nMOTION\n"
                   "Frames: 2\nFrame Time: 0.01\n0 100 0\n0 101 0\n")  # fmt: skip
    with pytest.raises(KinlogError, match=r"cannot map Kinect v2 joint\(s\) Head, ShoulderLeft"):
        load_motion(str(bvh), units="cm")


def test_place_puts_it_on_the_floor_centred_facing_plus_z() -> None:
    standing = builtin_motion("cross_arms", 2.0).positions
    moved = rotate_y(standing, 2.0) + np.array([3.0, 0.4, -7.0])
    placed = place(moved)
    assert placed[..., 1].min() == pytest.approx(0, abs=1e-12)
    np.testing.assert_allclose(placed[:, IDX["SpineBase"], [0, 2]].mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(torso_forward(placed[0]), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(placed, standing, atol=1e-9)


def test_place_floors_the_lowest_foot_not_a_hand_below_it() -> None:
    standing = builtin_motion("cross_arms", 1.0).positions.copy()
    standing[5:10, IDX["HandTipLeft"], 1] = -0.2  # reaching below the feet's level
    placed = place(standing + np.array([0.0, 1.04, 0.0]))  # and the floor a metre lower
    assert placed[:, FEET, 1].min() == pytest.approx(0, abs=1e-12)
    assert placed[:, IDX["HandTipLeft"], 1].min() == pytest.approx(-0.2, abs=1e-9)


def test_name_mapping_says_which_rig_family() -> None:
    names, depths = [n for n, _ in CMU], [d for _, d in CMU]
    assert name_mapping(names, depths)[1] == "CMU/cgspeed"
    mixamo = [f"mixamorig:{n}" for n, _ in CMU if n not in ("LHipJoint", "RHipJoint", "LowerBack")]
    assert name_mapping(mixamo, list(range(len(mixamo))))[1] == "Mixamo"
    mapping, family = name_mapping(["Hips", "LeftUpLeg"], [0, 1])
    assert family is None and mapping["HipLeft"] == (1,) and mapping["Head"] == ()


def test_sample_interpolates_and_clamps() -> None:
    positions = np.arange(3 * 25 * 3, dtype=float).reshape(3, 25, 3)
    motion = Motion("m", 10.0, positions)
    assert motion.duration_s == pytest.approx(0.2)
    got = motion.sample(np.array([-1.0, 0.05, 0.2, 5.0]))
    np.testing.assert_allclose(got[[0, 2, 3]], positions[[0, 2, 2]])
    np.testing.assert_allclose(got[1], 0.5 * (positions[0] + positions[1]))


@pytest.mark.parametrize("name", sorted(BUILTIN_MOTIONS))
def test_builtin_motions_are_plausible(name: str) -> None:
    motion = builtin_motion(name, 12.0, seed=3)
    p = motion.positions
    assert p.shape == (1441, 25, 3) and np.isfinite(p).all() and motion.rate_hz == 120
    lengths = np.stack([np.linalg.norm(p[:, a] - p[:, b], axis=1) for a, b in KINECT_V2.bones])
    np.testing.assert_allclose(np.ptp(lengths, axis=1), 0, atol=1e-9)  # rigid bones
    feet = p[:, FEET, 1].min(axis=1)
    assert feet.min() == pytest.approx(0, abs=1e-9) and feet.max() < 0.02  # a foot on the floor
    head = p[:, IDX["Head"], 1]
    assert head.min() > 1.45 and head.max() < 1.75
    np.testing.assert_allclose(torso_forward(p[0]), [0, 0, 1], atol=1e-9)
    speed = np.linalg.norm(np.diff(p, axis=0), axis=2).max() * motion.rate_hz
    assert speed < 8.0  # m/s: fast limbs, no teleporting joints
    moving = np.linalg.norm(p[:, IDX["WristLeft"]] - p[0, IDX["WristLeft"]], axis=1).max()
    assert moving > 0.2
    again = builtin_motion(name, 12.0, seed=3).positions
    other = builtin_motion(name, 12.0, seed=4).positions
    np.testing.assert_array_equal(again, p)
    assert not np.allclose(other, p)


def test_walk_circle_walks_forward_around_the_origin() -> None:
    motion = builtin_motion("walk_circle", 20.0)
    root = motion.positions[:, IDX["SpineBase"]]
    velocity = np.gradient(root, axis=0) * motion.rate_hz
    forward = torso_forward(motion.positions)
    along = np.sum(velocity * forward, axis=1) / np.linalg.norm(velocity, axis=1)
    assert np.median(along) > 0.95
    radius = np.linalg.norm(root[:, [0, 2]], axis=1)
    assert radius.min() > 0.7 and radius.max() < 1.3


@pytest.mark.parametrize(
    ("name", "frames", "skipped"),
    [("npybvh_cmu_example.bvh", 74, True), ("pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh", 1064, False)],
)  # fmt: skip
def test_shared_bvh_motions(shared_data: Path, name: str, frames: int, skipped: bool) -> None:
    motion = load_motion(str(shared_data / "bvh" / name))
    p = motion.positions
    assert p.shape == (frames, 25, 3) and np.isfinite(p).all()
    assert any("skipped frame 0" in n for n in motion.notes) is skipped
    assert p[..., 1].min() == pytest.approx(0, abs=1e-9)
    np.testing.assert_allclose(p[:, IDX["SpineBase"], [0, 2]].mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(torso_forward(p[0]), [0, 0, 1], atol=1e-9)
    assert 1.2 < np.median(p[:, IDX["Head"], 1]) < 1.8
    # Mapped bones of single BVH joints keep their length (only means and derivations move).
    knee, ankle = IDX["KneeLeft"], IDX["AnkleLeft"]
    shin = np.linalg.norm(p[:, knee] - p[:, ankle], axis=1)
    assert np.ptp(shin) < 1e-5 and 0.3 < shin[0] < 0.5
    assert motion.mapping["HandTipLeft"] in ("LeftHandIndex1_end", "derived")
    trimmed = load_motion(str(shared_data / "bvh" / name), duration_s=0.25)
    assert trimmed.n_frames == 31


def test_unknown_motion_is_a_one_line_error() -> None:
    with pytest.raises(KinlogError, match=r"neither a built-in motion .*walk_circle.* nor a file"):
        load_motion("moonwalk")
    with pytest.raises(KinlogError, match="duration must be positive"):
        builtin_motion("spin", 0.0)
