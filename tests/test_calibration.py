"""Calibration from skeletons: the real dual Azure set, and a known transform with mirroring."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rrd_helpers import read_rrd
from typer.testing import CliRunner

from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.session.calibration import (
    apply,
    calibrate_session,
    kabsch,
    rotation_angle_deg,
    tracked_pairs,
)
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import SampleMotion, wave_motion, write_kinect_csv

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
    from kinlog.session.calibration import calibration_error
    from kinlog.simulate.motion import builtin_motion
    from kinlog.simulate.writer import simulate_session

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
