"""BVH export of the fused skeleton: read back through kinlog's BVH reader (and an
independent parser, the ``bvh`` package, with scipy's Euler angles) to the fused positions.

Tolerance: a BVH's bone lengths are constant (the fused skeleton's median lengths), the fused
skeleton's vary from frame to frame. The exact invariant tested on every joint whose parent
has one child: its read-back error is at most its parent's plus how far that frame's fused
bone length is from the BVH's (``err_c <= err_p + |len_fused - len_bvh|``). The children of the
branch joints (SpineBase, SpineShoulder, wrists) add the fit residual of one rotation for
several bones; their bound is the overall one, checked as median and 95th percentile.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from converters.arrow_file import ArrowReader
from converters.bvh import BvhReader
from converters.schema import positions_array
from converters.skeletons import AZURE_KINECT, KINECT_V2, joint_map
from kinlog.cli import app
from kinlog.io.bvh import DEFAULT_BONE_M
from kinlog.session.calibration import calibrate_session
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.samples import wave_motion, write_kinect_csv
from kinlog.simulate.writer import simulate_session

runner = CliRunner()
V2 = list(KINECT_V2.joints)
PARENT = {child: parent for parent, child in KINECT_V2.bone_names()}
ONE_CHILD = {p for p in PARENT.values() if list(PARENT.values()).count(p) == 1}


def export(session: Path, out: Path, *extra: str) -> tuple[dict, np.ndarray]:
    """``kinlog export --bvh`` and ``kinlog fuse``: the BVH report and the fused positions
    (Kinect v2 joints, global frame, float64)."""
    result = runner.invoke(app, ["export", str(session), "--bvh", str(out), *extra, "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)["bvh"]
    fused_path = out.with_suffix(".arrow")
    result = runner.invoke(app, ["fuse", str(session), "-o", str(fused_path), "--no-diagnostics"])
    assert result.exit_code == 0, result.output
    with ArrowReader(fused_path) as reader:
        fused = reader.read_all()
        columns = joint_map(reader.meta.skeleton, KINECT_V2)
    return doc, positions_array(fused)[:, columns].astype(np.float64)


def read_back(path: Path) -> tuple[BvhReader, np.ndarray]:
    """The BVH through kinlog's reader, units inferred: the reader and the (F, 25, 3)
    positions of the Kinect v2 joints in metres."""
    with BvhReader(path) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    names = list(reader.meta.skeleton.joints)
    return reader, positions_array(table)[:, [names.index(j) for j in V2]].astype(np.float64)


def check_round_trip(
    doc: dict, got: np.ndarray, fused_global: np.ndarray, to_lab: np.ndarray
) -> np.ndarray:
    """The checks every BVH export must pass; returns the per joint and frame error (m)."""
    fused = fused_global @ to_lab[:3, :3].T + to_lab[:3, 3]
    assert got.shape == fused.shape and np.isfinite(got).all()
    error = np.linalg.norm(got - fused, axis=2)  # NaN where the fused joint is missing
    for child, parent in PARENT.items():
        c, p = V2.index(child), V2.index(parent)
        bvh_length = np.linalg.norm(got[:, c] - got[:, p], axis=1)
        fused_length = np.linalg.norm(fused[:, c] - fused[:, p], axis=1)
        # constant bone lengths, equal to the fused skeleton's median (to the file's 1e-8 m),
        # or the default length for a bone never seen
        assert np.ptp(bvh_length) < 1e-6, child
        seen = np.isfinite(fused_length)
        median = np.median(fused_length[seen]) if seen.any() else DEFAULT_BONE_M
        assert bvh_length[0] == pytest.approx(median, abs=1e-6), child
        if parent in ONE_CHILD:  # the exact chain bound
            seen = np.isfinite(fused_length)
            bound = error[seen, p] + np.abs(fused_length[seen] - bvh_length[seen])
            assert (error[seen, c] <= bound + 1e-6).all(), child
    head, feet = V2.index("Head"), [V2.index("FootLeft"), V2.index("FootRight")]
    assert (got[:, head, 1] > got[:, feet, 1].max(axis=1) + 0.3).all()  # upright, y up
    ok = np.isfinite(error)
    assert doc["error_mm"]["median"] == pytest.approx(np.median(error[ok]) * 1000, abs=0.01)
    return error[ok]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("bvh")
    simulate_session(tmp / "sim", builtin_motion("walk_circle", 3.0))
    doc, fused = export(tmp / "sim", tmp / "walk.bvh")
    return {"session": tmp / "sim", "path": tmp / "walk.bvh", "doc": doc, "fused": fused}


def test_bvh_round_trip_on_a_simulated_session(simulated: dict) -> None:
    reader, got = read_back(simulated["path"])
    session = open_session(simulated["session"])
    plan = session.plan()
    assert reader.meta.rate_hz == pytest.approx(plan.grid.rate_hz, rel=1e-9)
    assert len(got) == plan.grid.frames == simulated["doc"]["frames"]
    assert any(n.startswith("units inferred as cm") for n in reader.report.notes)
    floor = session.floor()
    assert floor is not None
    error = check_round_trip(simulated["doc"], got, simulated["fused"], floor.to_lab())
    # The stated tolerance on the simulated walk (measured: median 8.3 mm, p95 27 mm; the
    # worst joint is a thumb, whose fused bone length varies by 4 cm).
    assert np.median(error) < 0.012 and np.percentile(error, 95) < 0.040
    assert simulated["doc"]["coordinates"] == "lab_y_up" and simulated["doc"]["units"] == "cm"


def test_bvh_matches_an_independent_parser(simulated: dict) -> None:
    """The ``bvh`` package parses the text, scipy composes the Euler angles (intrinsic ZXY:
    R = Rz Rx Ry): the same positions as kinlog's reader."""
    bvh = pytest.importorskip("bvh", reason="the independent parser: pip install bvh")
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    mocap = bvh.Bvh(simulated["path"].read_text())
    _, want = read_back(simulated["path"])
    names = mocap.get_joints_names()
    assert names[0] == "SpineBase" and sorted(names) == sorted(V2)
    for frame in range(0, mocap.nframes, 7):
        glob: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name in names:
            channels = mocap.joint_channels(name)
            values = mocap.frame_joint_channels(frame, name, channels)
            angles = [v for c, v in zip(channels, values, strict=True) if c.endswith("rotation")]
            order = "".join(c[0] for c in channels if c.endswith("rotation"))
            local = rotation.from_euler(order.upper(), angles, degrees=True).as_matrix()
            parent = mocap.joint_parent(name)
            if parent is None:
                position = np.array(values[:3]) / 100
                glob[name] = (position, local)
            else:
                p_position, p_rotation = glob[parent.name]
                offset = np.array(mocap.joint_offset(name)) / 100
                glob[name] = (p_position + p_rotation @ offset, p_rotation @ local)
        got = np.array([glob[j][0] for j in V2])
        np.testing.assert_allclose(got, want[frame], atol=1e-7)


def test_bvh_fills_never_seen_frames(tmp_path: Path) -> None:
    """A joint the sensors never saw in the first frames is NaN in the fused stream there:
    held at its first fused position, reported, and the BVH has no gap."""
    motion = wave_motion(30)
    motion.tracking_state[:5, :, KINECT_V2.index("ThumbRight")] = 0
    write_kinect_csv(tmp_path / "k.csv", motion)
    create_session(tmp_path / "s", [("k", tmp_path / "k.csv")])
    doc, fused = export(tmp_path / "s", tmp_path / "o.bvh", "--frame", "camera")
    assert doc["filled"] == {"ThumbRight": 5} and np.isnan(fused[:5, V2.index("ThumbRight")]).all()
    assert any("interpolated" in note for note in doc["notes"])
    _, got = read_back(tmp_path / "o.bvh")
    assert np.isfinite(got).all()
    check_round_trip(doc, got, fused, np.array(doc["to_frame"]))


def test_bvh_round_trip_on_the_real_dual_azure(shared_data: Path, tmp_path: Path) -> None:
    """The real dual Azure Kinect set, calibrated from its skeletons: k4abt fused, exported as
    the Kinect v2 hierarchy through the Azure -> Kinect v2 joint map."""
    folder = shared_data / "azure-dual"
    create_session(tmp_path / "s", [("master", folder / "set01_master_positions_3d.csv"),
                                    ("sub", folder / "set01_sub_positions_3d.csv")])  # fmt: skip
    calibrate_session(open_session(tmp_path / "s"))
    doc, fused = export(tmp_path / "s", tmp_path / "az.bvh")
    reader, got = read_back(tmp_path / "az.bvh")
    assert reader.meta.rate_hz == pytest.approx(30.0, rel=1e-3)
    floor = open_session(tmp_path / "s").floor()
    assert floor is not None and doc["on_floor"]
    error = check_round_trip(doc, got, fused, floor.to_lab())
    # Measured: median 6.1 mm, p95 23 mm, max 76 mm.
    assert np.median(error) < 0.012 and np.percentile(error, 95) < 0.035


def test_bvh_chunked_solve_writes_the_same_motion(
    simulated: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Solving 7 frames at a time (angles unwrapped across chunks) writes the motion of one
    whole-session solve."""
    import kinlog.io.bvh as bvh_export

    monkeypatch.setattr(bvh_export, "SOLVE_FRAMES", 7)
    doc = bvh_export.export_bvh(open_session(simulated["session"]), tmp_path / "chunked.bvh")
    assert doc["error_mm"] == pytest.approx(simulated["doc"]["error_mm"], abs=1e-9)

    def motion(path: Path) -> np.ndarray:
        text = path.read_text()
        lines = text[text.index("Frame Time:") :].splitlines()[1:]
        return np.array([[float(v) for v in line.split()] for line in lines])

    np.testing.assert_allclose(motion(tmp_path / "chunked.bvh"), motion(simulated["path"]),
                               atol=2e-6)  # fmt: skip


def test_bvh_never_observed_joint_sits_at_its_rest_offset(tmp_path: Path) -> None:
    """A joint no sensor ever saw has no fused position at all: it is put at its rest offset
    (DEFAULT_BONE_M along its T-pose direction) from its parent, and the notes name it."""
    motion = wave_motion(20)
    motion.tracking_state[:, :, KINECT_V2.index("ThumbRight")] = 0
    write_kinect_csv(tmp_path / "k.csv", motion)
    create_session(tmp_path / "s", [("k", tmp_path / "k.csv")])
    doc, fused = export(tmp_path / "s", tmp_path / "o.bvh", "--frame", "camera")
    assert np.isnan(fused[:, V2.index("ThumbRight")]).all()
    assert any(n.endswith("rest offsets: ThumbRight") for n in doc["notes"])
    _, got = read_back(tmp_path / "o.bvh")
    bone = np.linalg.norm(got[:, V2.index("ThumbRight")] - got[:, V2.index("WristRight")], axis=1)
    np.testing.assert_allclose(bone, DEFAULT_BONE_M, atol=1e-6)
    check_round_trip(doc, got, fused, np.array(doc["to_frame"]))


def rotation_angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F,) angles (rad) between rotation matrices a and b (F, 3, 3)."""
    cos = (np.einsum("fij,fij->f", a, b) - 1) / 2
    return np.arccos(np.clip(cos, -1.0, 1.0))


def test_bvh_twist_from_real_azure_orientations(shared_data: Path, tmp_path: Path) -> None:
    """An Azure Kinect with its orientation export: the one-child joints whose k4abt
    orientation follows their bone take its twist. Positions are those of the twist-free
    export; the BVH joint's orientation keeps a near-constant offset from the sensor's."""
    from converters.schema import orientations_array
    from kinlog.io.bvh import export_bvh, quaternion_matrices

    folder = shared_data / "azure-dual"
    positions = folder / "set01_master_positions_3d.csv"
    orientations = folder / "set01_master_orientations_3d.csv"
    args = ["--kinect", f"m={positions}", "--orientations", f"m={orientations}"]
    result = runner.invoke(app, ["session", "create", str(tmp_path / "s"), *args])
    assert result.exit_code == 0, result.output
    session = open_session(tmp_path / "s")
    doc = export_bvh(session, tmp_path / "twist.bvh")
    plain = export_bvh(session, tmp_path / "plain.bvh", twist=False)
    assert {"ElbowLeft", "ElbowRight", "KneeLeft", "KneeRight"} <= set(
        doc["twist_from_orientations"]
    )
    assert plain["twist_from_orientations"] == []
    _, with_twist = read_back(tmp_path / "twist.bvh")
    _, without = read_back(tmp_path / "plain.bvh")
    np.testing.assert_allclose(with_twist, without, atol=2e-6)  # twist moves no joint
    # the sensor's orientations in the lab frame, one grid frame per row (one Kinect)
    _, table = session.source("m")
    sensed = np.array(doc["to_frame"])[:3, :3] @ quaternion_matrices(orientations_array(table))
    elbow = ["ElbowLeft", "ElbowRight"]
    spread = {}
    for name, path in (("twist", tmp_path / "twist.bvh"), ("plain", tmp_path / "plain.bvh")):
        with BvhReader(path) as reader:
            bvh = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
            names = list(reader.meta.skeleton.joints)
        glob = quaternion_matrices(orientations_array(bvh))
        for joint in elbow:
            k4abt = {"ElbowLeft": "ELBOW_LEFT", "ElbowRight": "ELBOW_RIGHT"}[joint]
            s = sensed[:, AZURE_KINECT.index(k4abt)]
            g = glob[:, names.index(joint)]
            ok = np.isfinite(s).all(axis=(1, 2))
            offset = np.transpose(s[ok], (0, 2, 1)) @ g[ok]  # R_s^T G: constant if twist kept
            u, _, vt = np.linalg.svd(offset.sum(axis=0))
            mean = u @ vt
            spread[name, joint] = np.degrees(np.median(rotation_angles(offset, mean[None])))
    for joint in elbow:  # measured: 1.0 and 0.6 deg with the twist, 8.8 and 9.9 without
        assert spread["twist", joint] < 3.0 < spread["plain", joint], spread
