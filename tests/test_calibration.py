"""Calibration from skeletons: the real dual Azure set, and a known transform with mirroring."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from rrd_helpers import read_rrd
from typer.testing import CliRunner

from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.session.calibration import (
    apply,
    calibrate_sensors,
    calibrate_session,
    calibration_error,
    kabsch,
    rotation_angle_deg,
    tracked_pairs,
)
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.samples import SampleMotion, wave_motion, write_kinect_csv
from kinlog.simulate.writer import simulate_session

runner = CliRunner()


def test_real_dual_azure_calibrates_under_2cm_and_records(
    shared_data: Path, tmp_path: Path
) -> None:
    folder = shared_data / "azure-dual"
    session = tmp_path / "azure"
    result = runner.invoke(
        app,
        [
            "session",
            "create",
            str(session),
            "--kinect",
            f"master={folder / 'set01_master_positions_3d.csv'}",
            "--kinect",
            f"sub={folder / 'set01_sub_positions_3d.csv'}",
        ],
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["calibrate", str(session), "--json"])
    assert result.exit_code == 0, result.output
    sub = json.loads(result.stdout)["sensors"]["sub"]
    # The torso joints are what calibrates; a plain Kabsch over them reaches ~1.1 cm here.
    assert sub["median_residual_m"] < 0.02
    assert sub["inliers"] > 800 and 10 < sub["rotation_deg"] < 80
    torso = ("PELVIS", "NECK", "SHOULDER_LEFT", "SHOULDER_RIGHT", "HIP_LEFT", "HIP_RIGHT")
    assert all(sub["per_joint_residual_m"][j] < 0.03 for j in torso)
    manifest = open_session(session).manifest
    assert not np.allclose(manifest.source("sub").to_global, np.eye(4))
    assert sub["status"] == "calibrated" and sub["rotation_spread_deg"] < 1.0
    # Against a plain Kabsch fit over every paired frame's torso joints both track: on those
    # very pairs (which the plain fit minimises) ours stays within 25 % of its residual.
    opened = open_session(session)
    plan = opened.plan()
    both = np.flatnonzero((plan.rows >= 0).all(axis=0))
    master, sub_view = opened.sensors()
    ref_pos, ref_track = master.gather(plan.rows[0, both], local=True)
    pos, track = sub_view.gather(plan.rows[1, both], local=True)
    pairs = tracked_pairs(ref_track, track, opened.skeleton)
    plain = kabsch(pos[pairs], ref_pos[pairs])
    ours = manifest.source("sub").to_global

    def residual(t: np.ndarray) -> float:
        return float(np.median(np.linalg.norm(apply(t, pos[pairs]) - ref_pos[pairs], axis=1)))

    assert residual(ours) <= 1.25 * residual(plain), (residual(ours), residual(plain))
    assert manifest.source("sub").calibration["median_residual_m"] == sub["median_residual_m"]
    out = tmp_path / "azure.rrd"
    result = runner.invoke(app, ["record", str(session), "-o", str(out)])
    assert result.exit_code == 0, result.output
    columns, _, _ = read_rrd(out)
    assert {"/world/master/skeleton", "/world/sub/skeleton", "/world/fused/skeleton"} <= set(
        columns
    )


def _rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(angle_deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _mirror(positions: np.ndarray) -> np.ndarray:
    """Left and right joints exchanged: what a Kinect seeing the back reports."""
    out = positions.copy()
    for left, right in KINECT_V2.left_right:
        out[..., [left, right], :] = positions[..., [right, left], :]
    return out


@pytest.mark.parametrize("mirrored_share", [0.0, 0.3])
def test_known_transform_recovered(tmp_path: Path, mirrored_share: float) -> None:
    rng = np.random.default_rng(5)
    truth = wave_motion(600, seed=9, noise_seed=0)
    rot = _rotation(np.array([0.1, 1.0, 0.05]), 70.0)  # sensor b: 70 deg round, 1.5 m off
    shift = np.array([1.2, 0.05, 0.9])
    seen = (truth.positions - shift) @ rot  # b's own frame: p_b = R^T (p - t)
    seen += rng.normal(0, 0.005, seen.shape)  # its own 5 mm noise
    mirrored = rng.random(len(seen)) < mirrored_share
    seen[mirrored] = _mirror(seen[mirrored])
    write_kinect_csv(tmp_path / "a.csv", truth)
    write_kinect_csv(tmp_path / "b.csv", SampleMotion(seen, truth.tracking_state, truth.present))
    session = create_session(tmp_path / "s", [("a", tmp_path / "a.csv"), ("b", tmp_path / "b.csv")])
    fit = calibrate_session(session)["b"]
    assert rotation_angle_deg(fit.to_reference[:3, :3].T @ rot) < 0.5
    assert np.linalg.norm(fit.to_reference[:3, 3] - shift) < 0.01
    assert abs(fit.mirrored - mirrored.sum()) <= 0.02 * len(seen)
    assert fit.inliers >= (1 - mirrored_share) * len(seen) * 0.95


def test_calibration_error_against_truth(tmp_path: Path) -> None:
    """A simulated session reports its manifest's transforms against truth/: zero when the
    manifest holds the truth, the known offset after moving one sensor by 10 cm."""
    simulate_session(tmp_path / "sim", builtin_motion("kick", 2.0, 0), seed=0)
    session = open_session(tmp_path / "sim")
    errors = calibration_error(session)
    assert errors is not None and set(errors) == {s.name for s in session.manifest.kinects}
    assert all(e["rotation_deg"] < 1e-3 and e["translation_m"] < 1e-6 for e in errors.values())
    spec = session.manifest.source("kinect1")
    moved = spec.to_global.copy()
    moved[0, 3] += 0.1
    session.manifest = session.manifest.with_source(
        type(spec)(spec.name, spec.role, spec.file, spec.skeleton, moved, spec.clock_offset_ns)
    )
    assert calibration_error(session)["kinect1"]["translation_m"] == pytest.approx(0.1)
    assert calibration_error(open_session(tmp_path / "sim")) is not None
    assert (
        calibration_error(create_session(tmp_path / "real", [("a", _write(tmp_path / "a.csv"))]))
        is None
    )  # no truth/ beside a real capture


def _write(path: Path) -> Path:
    write_kinect_csv(path, wave_motion(10))
    return path


# --- The pair graph, the joint refinement and the clock shift found with the pose -----------


def _pose(axis: np.ndarray, angle_deg: float, shift: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = _rotation(axis, angle_deg), shift
    return out


def test_joint_refinement_recovers_known_poses() -> None:
    """Three sensors placed around points seen by every pair: noise-free, the refinement
    lands on the true poses from a start 5 degrees and 20 cm off (the minimum of its sum is
    the truth); with one pair's correspondences biased by 5 cm, the joint solution spreads
    the bias over the cycle as least squares on a triangle does by hand."""
    from kinlog.session.posegraph import Link, refine, weighted_kabsch

    rng = np.random.default_rng(2)
    truth = {0: np.eye(4), 1: _pose(np.array([0.0, 1, 0]), 60, np.array([2.0, 0, 1])),
             2: _pose(np.array([0.1, 1, 0]), -70, np.array([-2.0, 0.1, 1.5]))}  # fmt: skip
    world = rng.uniform(-0.5, 0.5, (400, 3)) + np.array([0, 1, 3])
    frame = np.repeat(np.arange(40), 10)

    def seen(sensor: int) -> np.ndarray:  # the points in the sensor's own frame
        return apply(np.linalg.inv(truth[sensor]), world)

    links = [Link(a, b, seen(b), seen(a), frame) for a, b in ((0, 1), (0, 2), (1, 2))]
    start = {0: np.eye(4), 1: truth[1] @ _pose(np.array([1.0, 0, 0]), 5, np.array([0.2, 0, 0])),
             2: truth[2] @ _pose(np.array([0.0, 0, 1]), -5, np.array([0, 0.2, 0]))}  # fmt: skip
    out = refine(start, links, fixed={0})
    for s in (1, 2):
        assert rotation_angle_deg(out[s][:3, :3].T @ truth[s][:3, :3]) < 1e-4
        assert np.linalg.norm(out[s][:3, 3] - truth[s][:3, 3]) < 1e-6
    # One link only: the refinement is a plain weighted Kabsch of that link.
    alone = refine(start, links[:1], fixed={0})
    assert np.allclose(alone[1], weighted_kabsch(links[0].src, links[0].dst, np.ones(400)))
    # A biased pair (0, 2): alone it puts sensor 2 off; with (0, 1) and (1, 2) it is less.
    biased = Link(0, 2, seen(2), seen(0) + np.array([0.05, 0, 0]), frame)
    tree = refine(start, [links[0], biased], fixed={0})
    joint = refine(start, [links[0], biased, links[2]], fixed={0})
    off_tree = np.linalg.norm(tree[2][:3, 3] - truth[2][:3, 3])
    off_joint = np.linalg.norm(joint[2][:3, 3] - truth[2][:3, 3])
    # Least squares on the triangle by hand (x1, x2 the translation errors of sensors 1, 2
    # along the bias b): min x1^2 + (x2 - b)^2 + (x2 - x1)^2 gives x1 = b / 3, x2 = 2 b / 3.
    assert off_tree == pytest.approx(0.05, abs=1e-6)
    assert off_joint == pytest.approx(2 / 3 * 0.05, abs=1e-5)
    assert np.linalg.norm(joint[1][:3, 3] - truth[1][:3, 3]) == pytest.approx(0.05 / 3, abs=1e-5)


def test_side_on_sensor_calibrates_through_its_neighbour(tmp_path: Path) -> None:
    """Sensor c shares 5 frames with the reference a (too few for a fit) but 200 with b:
    it is calibrated through b (``via``), its pose within 0.5 deg and 1 cm of the truth the
    data were made with, and the record names the pairs the joint refinement used."""
    motion = wave_motion(300, seed=9, noise_seed=0)
    rng = np.random.default_rng(4)
    poses = {"b": _pose(np.array([0.0, 1, 0]), 50, np.array([1.5, 0, 0.6])),
             "c": _pose(np.array([0.05, 1, 0]), 95, np.array([2.4, 0.05, 2.2]))}  # fmt: skip
    write_kinect_csv(tmp_path / "a.csv", motion, frames=list(range(105)))
    for name, pose in poses.items():
        seen = apply(np.linalg.inv(pose), motion.positions) + rng.normal(0, 0.005,
                                                                          motion.positions.shape)
        frames = list(range(300)) if name == "b" else list(range(100, 300))
        write_kinect_csv(tmp_path / f"{name}.csv",
                         SampleMotion(seen, motion.tracking_state, motion.present), frames=frames)
    session = create_session(tmp_path / "s", [(n, tmp_path / f"{n}.csv") for n in "abc"])
    outcomes = calibrate_sensors(session)
    assert outcomes["b"].status == "calibrated" and outcomes["c"].status == "calibrated", outcomes
    fit = outcomes["c"].fit
    assert fit is not None and fit.via == "b" and "b" in fit.links
    assert rotation_angle_deg(fit.to_reference[:3, :3].T @ poses["c"][:3, :3]) < 0.5
    assert np.linalg.norm(fit.to_reference[:3, 3] - poses["c"][:3, 3]) < 0.01
    record = open_session(tmp_path / "s").manifest.source("c").calibration
    assert record["via"] == "b" and record["rotation_spread_deg"] < 1.0


def _true_offsets(directory: Path) -> dict[str, int]:
    doc = tomllib.loads((directory / "truth" / "clock_offsets.toml").read_text())
    return {name: entry["clock_offset_ns"] for name, entry in doc.items()}


def test_clock_offset_the_speed_correlation_got_wrong_is_found(tmp_path: Path) -> None:
    """Walking a circle at a near-constant speed: the speed correlation puts kinect1's clock
    6.5 s off (checked against the simulator's truth); calibration scans the clock shifts
    by the pose and lands within a millisecond, both sensors within 1 degree and 3 cm, and
    records the offset it replaced."""
    from kinlog.simulate.rig import Rig

    simulate_session(tmp_path / "s", builtin_motion("walk_circle", 12.0, 0),
                     Rig(sensors=3, arc_deg=90), seed=0, calibrated=False)  # fmt: skip
    session = open_session(tmp_path / "s")
    truth = _true_offsets(tmp_path / "s")
    speed = session.estimate_offsets()
    assert abs(speed["kinect1"].offset_ns - truth["kinect1"]) > 1_000_000_000
    session.set_offsets({n: e.offset_ns for n, e in speed.items()})
    outcomes = calibrate_sensors(session)
    errors = calibration_error(session)
    assert errors is not None
    for name in ("kinect1", "kinect3"):
        assert outcomes[name].status == "calibrated", outcomes[name]
        assert errors[name]["rotation_deg"] < 1 and errors[name]["translation_m"] < 0.03
        offset = session.manifest.source(name).clock_offset_ns
        assert abs(offset - truth[name]) < 1_000_000, (name, offset, truth[name])
    record = session.manifest.source("kinect1").calibration
    assert record["clock_offset_was_ns"] == speed["kinect1"].offset_ns


def test_a_uniform_spin_is_refused_as_ambiguous(tmp_path: Path) -> None:
    """A rigid body turning at a constant rate at the rig's centre: a clock shift of dt is
    exactly a rotation by the turn of dt about the spin axis, so several shifts explain the
    frames equally with different poses. Every sensor is refused as ambiguous; none is
    accepted."""
    from kinlog.errors import KinlogError
    from kinlog.simulate.motion import Motion, rest_pose, rotate_y
    from kinlog.simulate.rig import Rig

    times = np.arange(0, 12.0, 1 / 120)
    positions = np.stack([rotate_y(rest_pose(), 2 * np.pi * t / 3.0) for t in times])
    simulate_session(tmp_path / "s", Motion("uniform_spin", 120.0, positions),
                     Rig(sensors=3, arc_deg=90), seed=0, calibrated=False)  # fmt: skip
    session = open_session(tmp_path / "s")
    outcomes = calibrate_sensors(session)
    assert set(outcomes) == {"kinect1", "kinect3"}
    for outcome in outcomes.values():
        assert outcome.status == "refused" and "ambiguous" in outcome.reason, outcome.reason
    with pytest.raises(KinlogError, match="no sensor calibrated"):
        calibrate_session(open_session(tmp_path / "s"))


def test_thirteen_frames_no_pose_explains_are_refused(tmp_path: Path) -> None:
    """The old failure: 13 frames that no transform explains (paired at other moments) once
    gave a fit on 1 agreeing frame, 155 degrees off. Sensor c's 13 frames have every joint
    scattered by 30 cm (a tracker gone wrong): whatever clock shift the scan tries, c is
    refused with a reason, and b, which sees the subject, is still calibrated."""
    motion = wave_motion(300, seed=9)
    rot = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    seen = (motion.positions - np.array([1.5, 0, 1])) @ rot
    scattered = seen + np.random.default_rng(1).normal(0, 0.3, seen.shape)
    write_kinect_csv(tmp_path / "a.csv", motion)
    write_kinect_csv(tmp_path / "b.csv", SampleMotion(seen, motion.tracking_state, motion.present))
    write_kinect_csv(tmp_path / "c.csv", SampleMotion(scattered, motion.tracking_state,
                                                      motion.present), frames=list(range(100, 113)))
    session = create_session(tmp_path / "s", [(n, tmp_path / f"{n}.csv") for n in "abc"])
    outcomes = calibrate_sensors(session)
    assert outcomes["b"].status == "calibrated"
    assert outcomes["c"].status == "refused" and outcomes["c"].reason, outcomes["c"]
    assert open_session(tmp_path / "s").manifest.source("c").origin == "refused"


def test_shift_scan_finds_a_known_frame_shift() -> None:
    """Sensor b sees the wave motion rotated and shifted, its clock 17 frames late and some
    frames mirrored: the pose scan's best shift is exactly those 17 frames (at 30 Hz)."""
    from kinlog.session.calibration import _mirror
    from kinlog.session.spacetime import candidate_shifts, scan_shifts

    motion = wave_motion(400, seed=5)
    period = 1e9 / 30
    times = np.round(np.arange(400) * period).astype(np.int64)
    pose = _pose(np.array([0.0, 1, 0]), 80, np.array([2.0, 0, 1]))
    positions = motion.positions[:, 0]  # (frames, joints, 3): the one body
    seen = apply(np.linalg.inv(pose), positions)
    mirror = _mirror(KINECT_V2)
    flipped = (np.arange(400) // 50) % 3 == 0
    seen[flipped] = seen[flipped][:, mirror]
    ok = motion.tracking_state[:, 0] == 2
    late = times - 17 * round(period)  # b's clock reads 17 frames early: shift it by +17
    scan = scan_shifts((times, positions, ok), (late, seen, ok), period, mirror)
    best = candidate_shifts(scan, 3)
    assert round(best[0] / period) == 17, [round(b / period) for b in best]
