"""BVH: the two shared real files (units, bone lengths, T-pose) and generated files (rotation
orders checked against hand-written rotations, CRLF and tabs, 6-channel joints, End Sites,
errors naming the line, mutations that never crash)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from converters.arrow_file import ArrowReader, write_arrow
from converters.bvh import EXTENT_SHORT, STATURE_RANGE_M, UNITS, BvhReader
from converters.errors import ConversionError
from converters.registry import detect, open_reader
from converters.schema import orientations_array, positions_array, tracking_array


def read(path: Path, **options):
    """(reader after reading, positions (F, J, 3), orientations (F, J, 4))."""
    with open_reader(path, **options) as reader:
        batches = list(reader.batches())
    positions = np.concatenate([positions_array(b) for b in batches]).astype(float)
    orientations = np.concatenate([orientations_array(b) for b in batches]).astype(float)
    return reader, positions, orientations


def offset_norms(path: Path) -> dict[str, float]:
    """OFFSET norm of each joint of a BVH, read with plain string handling (End Sites under
    their parent's name + '_end')."""
    norms, names = {}, []
    tokens = path.read_text().split("MOTION")[0].replace("{", " { ").replace("}", " } ").split()
    for i, token in enumerate(tokens):
        if token in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
        elif token == "End":
            names.append(names[-1] + "_end")
        elif token == "OFFSET":
            norms.setdefault(names[-1], float(np.linalg.norm(np.array(tokens[i + 1 : i + 4],
                                                                      dtype=float))))  # fmt: skip
    return norms


@pytest.mark.parametrize(
    ("name", "units", "frames", "tpose"),
    [("npybvh_cmu_example.bvh", "cmu", 75, True),
     ("pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh", "inch", 1064, False)],
)  # fmt: skip
def test_shared_files(shared_data: Path, name: str, units: str, frames: int, tpose: bool) -> None:
    path = shared_data / "bvh" / name
    reader, positions, orientations = read(path)
    assert detect(path).name == "bvh"
    assert reader.report.rows == len(positions) == frames
    assert reader.meta.rate_hz == pytest.approx(120, rel=1e-4)
    assert reader.meta.skeleton.name == "bvh:Hips" and reader.meta.coordinates == "bvh_y_up"
    assert f"units inferred as {units}" in reader.report.notes[0]
    assert reader.leading_tpose is tpose
    assert any("T-pose" in note for note in reader.report.notes) is tpose
    # Rest-pose height in range, the unit factor being the README's.
    rest = reader.hierarchy.rest_positions() * reader.scale
    assert EXTENT_SHORT * STATURE_RANGE_M[0] <= np.ptp(rest[:, 1]) <= STATURE_RANGE_M[1]
    assert reader.scale == UNITS[units]
    # Bone lengths constant across frames and equal to the OFFSET norm times the unit factor.
    skeleton = reader.meta.skeleton
    norms = offset_norms(path)
    for parent, child in skeleton.bones:
        length = np.linalg.norm(positions[:, child] - positions[:, parent], axis=1)
        expected = norms[skeleton.joints[child]] * UNITS[units]
        np.testing.assert_allclose(length, expected, atol=2e-6, err_msg=skeleton.joints[child])
    np.testing.assert_allclose(np.linalg.norm(orientations, axis=2), 1, atol=1e-6)
    ends = [j for j in skeleton.joints if j.endswith("_end")]
    assert "Head_end" in ends and len(ends) == path.read_text().count("End Site")


def test_shared_file_round_trip_and_timestamps(shared_data: Path, tmp_path: Path) -> None:
    path = shared_data / "bvh" / "npybvh_cmu_example.bvh"
    with open_reader(path, units="cmu") as reader:
        write_arrow(tmp_path / "cmu.arrow", reader.schema, reader.batches(), reader.report)
    with ArrowReader(tmp_path / "cmu.arrow") as back:
        table = back.read_all()
        assert back.report.notes[0] == "units cmu given: 0.056444 m per file unit"
    frames = table.column("frame").to_numpy()
    np.testing.assert_array_equal(table.column("device_timestamp_ns").to_numpy(),
                                  np.round(frames * 0.0083333 * 1e9))  # fmt: skip
    assert (tracking_array(table) == 2).all()


# --- generated files -------------------------------------------------------------------


def rx(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


AXIS = {"X": rx, "Y": ry, "Z": rz}


def chain_bvh(order: str, frames: list[list[float]], child_channels: str = "",
              frame_time: str = "0.0333333") -> str:  # fmt: skip
    """A root with position + rotation channels in ``order`` and a child 10 units up (with
    ``child_channels``), ending in an End Site 5 units along x."""
    rot = " ".join(f"{a}rotation" for a in order)
    n_child = len(child_channels.split())
    child = f"    CHANNELS {n_child} {child_channels}\n" if n_child else ""
    lines = [
        "HIERARCHY", "ROOT Hips", "{", "  OFFSET 0 0 0",
        f"  CHANNELS 6 Xposition Yposition Zposition {rot}",
        "  JOINT Chest", "  {", "    OFFSET 0 10 0", child.rstrip("\n"),
        "    End Site", "    {", "      OFFSET 5 0 0", "    }", "  }", "}",
        "MOTION", f"Frames: {len(frames)}", f"Frame Time: {frame_time}",
        *(" ".join(f"{v:g}" for v in f) for f in frames),
    ]  # fmt: skip
    return "\n".join(line for line in lines if line) + "\n"


def write(tmp_path: Path, text: str, name: str = "gen.bvh", newline: str = "\n") -> Path:
    path = tmp_path / name
    path.write_bytes(text.replace("\n", newline).encode())
    return path


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX", "ZYX"])
def test_rotation_orders_match_hand_computed_rotations(tmp_path: Path, order: str) -> None:
    angles = [[30.0, -50.0, 75.0], [0.0, 90.0, -20.0], [-120.0, 10.0, 45.0]]
    frames = [[1.0, 2.0, 3.0, *a] for a in angles]
    _, positions, orientations = read(write(tmp_path, chain_bvh(order, frames)), units="m")
    for k, a in enumerate(angles):
        rotation = AXIS[order[0]](a[0]) @ AXIS[order[1]](a[1]) @ AXIS[order[2]](a[2])
        root = np.array([1.0, 2.0, 3.0])
        np.testing.assert_allclose(positions[k, 0], root, atol=1e-5)
        np.testing.assert_allclose(positions[k, 1], root + rotation @ [0, 10, 0], atol=1e-5)
        np.testing.assert_allclose(positions[k, 2], positions[k, 1] + rotation @ [5, 0, 0],
                                   atol=1e-5)  # fmt: skip
        w, x, y, z = orientations[k, 0]
        quat = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        np.testing.assert_allclose(quat, rotation, atol=1e-6)


def test_a_worked_example(tmp_path: Path) -> None:
    """ZXY with Z = 90, X = 90: the child offset (0, 10, 0) turns by X first to (0, 0, 10),
    which Z leaves alone; the End Site's (5, 0, 0) stays on x under X, Z turns it to y."""
    text = chain_bvh("ZXY", [[0, 0, 0, 90, 90, 0]])
    _, positions, _ = read(write(tmp_path, text), units="m")
    np.testing.assert_allclose(positions[0], [[0, 0, 0], [0, 0, 10], [0, 5, 10]], atol=1e-5)


def test_crlf_and_tabs_read_the_same(tmp_path: Path) -> None:
    text = chain_bvh("ZXY", [[0, 1, 0, 10, 20, 30], [0, 1, 0, 11, 21, 31]])
    plain = read(write(tmp_path, text), units="m")[1]
    tabbed = text.replace("  ", "\t").replace(" ", "\t ")
    for newline in ("\r\n", "\n"):
        other = read(write(tmp_path, tabbed, f"t{len(newline)}.bvh", newline), units="m")[1]
        np.testing.assert_array_equal(other, plain)


def test_position_channels_beyond_the_root_replace_the_offset(tmp_path: Path) -> None:
    child = "Zrotation Xposition Yposition Zposition Xrotation Yrotation"
    frames = [[0, 0, 0, 0, 0, 0, 90, 1, 2, 3, 0, 0]]
    reader, positions, _ = read(write(tmp_path, chain_bvh("ZXY", frames, child)), units="m")
    assert reader.hierarchy.n_channels == 12
    np.testing.assert_allclose(positions[0, 1], [1, 2, 3], atol=1e-6)  # not (1, 12, 3)
    np.testing.assert_allclose(positions[0, 2], [1, 7, 3], atol=1e-5)  # Z 90 turns x into y


def test_end_sites_and_name_clashes(tmp_path: Path) -> None:
    text = chain_bvh("ZXY", [[0] * 6]).replace("  JOINT Chest", "  JOINT Hips_end")
    reader = read(write(tmp_path, text), units="m")[0]
    assert reader.meta.skeleton.joints == ("Hips", "Hips_end", "Hips_end_end")
    text = chain_bvh("ZXY", [[0] * 6]).replace("      OFFSET 5 0 0\n    }\n",
                                               "      OFFSET 5 0 0\n    }\n    JOINT Chest_end"
                                               "\n    {\n      OFFSET 0 1 0\n    }\n")  # fmt: skip
    reader = read(write(tmp_path, text), units="m")[0]
    assert reader.meta.skeleton.joints == ("Hips", "Chest", "Chest_end2", "Chest_end")
    assert reader.meta.skeleton.bone_names() == [("Hips", "Chest"), ("Chest", "Chest_end2"),
                                                 ("Chest", "Chest_end")]  # fmt: skip


def test_units_option_and_inference(tmp_path: Path) -> None:
    # 170 units tall: centimetres; 1.7 units: metres; 67 units: inches.
    for height, unit in ((170, "cm"), (1.7, "m"), (67, "inch"), (1700, "mm")):
        text = chain_bvh("ZXY", [[0] * 6]).replace("OFFSET 0 10 0", f"OFFSET 0 {height} 0")
        reader, _, _ = read(write(tmp_path, text))
        assert reader.scale == UNITS[unit] and "outside" not in reader.report.notes[0]
    text = chain_bvh("ZXY", [[0] * 6])  # 10 units: no unit makes an adult
    reader = read(write(tmp_path, text))[0]
    assert "outside the 1.4-2.1 m of an adult" in reader.report.notes[0]
    assert read(write(tmp_path, text), units="0.5")[1][0, 1, 1] == 5.0
    with pytest.raises(ConversionError, match="unknown units 'furlong'"):
        read(write(tmp_path, text), units="furlong")
    with pytest.raises(ConversionError, match="takes no option 'units'"):
        open_reader(write(tmp_path, "1,2\n", "x.csv"), format="kinect_v2_csv", units="m")


def tpose_bvh(frames: list[list[float]]) -> str:
    """Hips with shoulders 3 units to each side, arms of 10 and legs of 16: channels the
    root's position and yaw (Y), and each arm's Z rotation (degrees)."""
    arm = ("  JOINT {s}Arm\n  {{\n    OFFSET {x3} 5 0\n    CHANNELS 1 Zrotation\n"
           "    End Site\n    {{\n      OFFSET {x} 0 0\n    }}\n  }}\n")  # fmt: skip
    leg = "  JOINT {s}Leg\n  {{\n    OFFSET {x} -16 0\n    CHANNELS 0\n  }}\n"
    body = "".join(arm.format(s=s, x=x, x3=0.3 * x) + leg.format(s=s, x=x / 5) for s, x in
                   (("Left", 10), ("Right", -10)))  # fmt: skip
    rows = "\n".join(" ".join(f"{v:g}" for v in f) for f in frames)
    return (f"HIERARCHY\nROOT Hips\n{{\n  OFFSET 0 0 0\n  CHANNELS 4 Xposition Yposition "
            f"Zposition Yrotation\n{body}}}\nMOTION\nFrames: {len(frames)}\nFrame Time: 0.01\n"
            f"{rows}\n")  # fmt: skip


def test_leading_tpose_is_flagged_not_dropped(tmp_path: Path) -> None:
    # Frame 0 arms out, then arms down (Z -90 left, +90 right) and turned: flagged.
    moving = [[0.01 * k, 36, 0, 40 + k, -90, 90] for k in range(20)]
    reader, positions, _ = read(write(tmp_path, tpose_bvh([[0, 36, 0, 0, 0, 0], *moving])),
                                units="inch")  # fmt: skip
    assert reader.leading_tpose and len(positions) == 21
    assert "frame 0 is a reference T-pose, not motion (kept)" in reader.report.notes
    # Motion that starts in a T-pose and moves on smoothly is motion.
    smooth = [[0, 36, 0, k, -k, k] for k in range(20)]
    assert not read(write(tmp_path, tpose_bvh(smooth)), units="inch")[0].leading_tpose
    # A jump with the arms down is a glitch, not a T-pose.
    down = [[0, 36, 0, 0, -90, 90], *moving]
    assert not read(write(tmp_path, tpose_bvh(down)), units="inch")[0].leading_tpose


def test_a_zero_rotation_first_frame_is_a_reference_pose_whatever_its_shape(
    tmp_path: Path,
) -> None:
    # The rest pose has the arms down (no T-pose); frame 0 turns nothing, then a jump.
    arms_down = tpose_bvh([[0, 36, 0, 0, 0, 0], *[[0.01 * k, 36, 0, 40 + k, 45, -45]
                                                  for k in range(20)]])  # fmt: skip
    text = arms_down.replace("OFFSET 10 0 0", "OFFSET 0 -10 0").replace(
        "OFFSET -10 0 0", "OFFSET 0 -10 0"
    )
    reader = read(write(tmp_path, text), units="inch")[0]
    assert reader.leading_tpose
    assert "frame 0 is a reference rest pose, not motion (kept)" in reader.report.notes
    # The same first frame with any joint turned is motion (a glitch, not a reference).
    glitch = text.replace("\n0 36 0 0 0 0\n", "\n0 36 0 0 1 0\n")
    assert not read(write(tmp_path, glitch), units="inch")[0].leading_tpose


def test_names_with_spaces(tmp_path: Path) -> None:
    text = (
        chain_bvh("ZXY", [[0] * 6])
        .replace("ROOT Hips", "ROOT Bip01 Pelvis")
        .replace("  JOINT Chest\n  {", "  JOINT Bip01 L Thigh{")
    )
    reader = read(write(tmp_path, text), units="m")[0]
    assert reader.meta.skeleton.joints == ("Bip01 Pelvis", "Bip01 L Thigh", "Bip01 L Thigh_end")


def test_root_position_as_displacement_from_the_offset(tmp_path: Path) -> None:
    # iClone: the root OFFSET holds the hip height (95), the channels move about zero.
    frames = [[1, 0.5 * k, 2, 0, 0, 0] for k in range(4)]
    text = (
        chain_bvh("ZXY", frames)
        .replace("  OFFSET 0 0 0", "  OFFSET 3 95 0")
        .replace("OFFSET 0 10 0", "OFFSET 0 70 0")
    )
    reader, positions, _ = read(write(tmp_path, text), units="cm")
    np.testing.assert_allclose(positions[:, 0], [[0.04, 0.95 + 0.005 * k, 0.02]
                                                 for k in range(4)], atol=1e-6)  # fmt: skip
    assert any("added to the OFFSET" in n for n in reader.report.notes)
    # OFFSET and channels both holding the height (PyMO, Mixamo): the channels replace it.
    rows = "".join(f"1 {95 + k} 2 0 0 0\n" for k in range(4))
    replaced = text.split("MOTION")[0] + f"MOTION\nFrames: 4\nFrame Time: 0.0333333\n{rows}"
    reader, positions, _ = read(write(tmp_path, replaced), units="cm")
    np.testing.assert_allclose(positions[:, 0, 1], [0.95 + 0.01 * k for k in range(4)], atol=1e-6)
    assert not any("added" in n for n in reader.report.notes)


def test_units_from_a_standing_frame_when_the_rest_pose_does_not_stand(tmp_path: Path) -> None:
    # Rest pose: the chest 40 up and 160 forward (no unit makes 40 an adult); frame 0 turns
    # it upright (X -75.96 degrees): 164.9 high, centimetres.
    text = chain_bvh("ZXY", [[0, 0, 0, 0, -75.963757, 0]]).replace(
        "OFFSET 0 10 0", "OFFSET 0 40 160"
    )
    reader = read(write(tmp_path, text))[0]
    assert reader.scale == UNITS["cm"]
    assert reader.report.notes[0] == ("units inferred as cm (0.01 m): most upright frame "
                                      "height 1.65 m")  # fmt: skip
    # A tall rig (2.05 m) in centimetres is no warning either.
    tall = chain_bvh("ZXY", [[0] * 6]).replace("OFFSET 0 10 0", "OFFSET 0 205 0")
    reader = read(write(tmp_path, tall))[0]
    assert reader.scale == UNITS["cm"] and "outside" not in reader.report.notes[0]


def test_batches_are_chunks_of_the_same_stream(tmp_path: Path) -> None:
    frames = [[k, 0, 0, k, 2 * k, 3 * k] for k in range(50)]
    path = write(tmp_path, chain_bvh("YZX", frames))
    whole = read(path, units="m")[1]
    with BvhReader(path, batch_rows=7, units="m") as reader:
        batches = list(reader.batches())
    assert [b.num_rows for b in batches] == [7] * 7 + [1]
    np.testing.assert_array_equal(np.concatenate([positions_array(b) for b in batches]), whole)
    assert np.concatenate([b.column("frame").to_numpy() for b in batches]).tolist() == list(
        range(50)
    )


@pytest.mark.parametrize(
    ("edit", "words", "line"),
    [
        (lambda t: t.replace("0 1 0 40 50 60\n", ""), "file ends after 1 of the 2 frames", 19),
        (lambda t: t.replace("0 1 0 40 50 60", "0 1 0 40 50"), "expected 6 fields, found 5", 19),
        (lambda t: t.replace("0 1 0 40 50 60", "0 1 0 40 x 60"), "field 5 is not a finite", 19),
        (lambda t: t.replace("10 20 30\n0 1 0", "10 20\n30 0 1 0"), "expected 6 fields, found 5",
         18),
        (lambda t: t + "1 2 3 4 5 6\n", "data after the last of the 2 frames", 20),
        (lambda t: t.replace("Xrotation", "Wrotation"), "unknown channel name 'Wrotation'", 5),
        (lambda t: t.replace("  JOINT Chest\n  {", "  JOINT Chest\n"),
         "malformed hierarchy: expected '{', found 'OFFSET'", 8),
        (lambda t: t.replace("    OFFSET 0 10 0\n", ""), "'Chest' (line 6) has no OFFSET", 12),
        (lambda t: t.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), "y must be a number", 8),
        (lambda t: t.replace("  }\n}\n", "  }\n"), "unexpected 'MOTION' inside 'Hips'", 14),
        (lambda t: t.replace("}\nMOTION", "}\n}\nMOTION"), "ROOT or MOTION, found '}'", 15),
        (lambda t: t.replace("Frame Time: 0.0333333", "Frame Time: 0"), "must be positive", 17),
        (lambda t: t.split("MOTION")[0], "file ends where MOTION should be", 15),
        (lambda t: "HIERARCHY\nMOTION\n", "malformed hierarchy: expected ROOT, found 'MOTION'", 2),
    ],
)  # fmt: skip
def test_errors_name_file_and_line(tmp_path: Path, edit, words: str, line: int) -> None:
    text = edit(chain_bvh("ZXY", [[0, 1, 0, 10, 20, 30], [0, 1, 0, 40, 50, 60]]))
    path = write(tmp_path, text)
    with pytest.raises(ConversionError) as err:
        read(path, units="m")
    assert words in str(err.value) and f"{path}: line {line}: " in str(err.value), str(err.value)


SAMPLE = chain_bvh("ZXY", [[0, 1, 0, k, 2 * k, 3 * k] for k in range(4)], "Xrotation Yrotation")


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(kind=st.sampled_from(["truncate", "garble", "lines"]), data=st.data())
def test_mutated_files_convert_or_raise_conversion_error(tmp_path: Path, kind: str, data) -> None:
    raw = SAMPLE.encode()
    if kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif kind == "garble":
        at = data.draw(st.integers(0, len(raw) - 1))
        raw = raw[:at] + bytes([data.draw(st.integers(0, 255))]) + raw[at + 1 :]
    else:
        lines = raw.split(b"\n")
        i = data.draw(st.integers(0, len(lines) - 1))
        raw = b"\n".join(lines[:i] + lines[i + 1 :])
    path = tmp_path / "m.bvh"
    path.write_bytes(raw)
    try:
        read(path, units="m")
    except ConversionError as err:
        assert str(err).startswith(str(path))
