"""A session with Kinects and a Motive marker-only export as mocap evaluates through a
marker-to-joint mapping (issue: mocap formats)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import SampleMotion, wave_motion, write_kinect_csv, write_motive_csv

runner = CliRunner()
N = 120


def test_marker_export_serves_as_mocap(tmp_path: Path) -> None:
    truth = wave_motion(N, seed=6, noise_seed=0)
    joints = truth.positions[:, 0]  # (N, 25, 3), the true joints at 30 Hz
    # Two Kinects that see every joint exactly 2 cm above the truth (both tracked).
    seen = truth.positions + np.array([0.0, 0.02, 0.0])
    all_tracked = np.full_like(truth.tracking_state, 2)
    for i in range(2):
        write_kinect_csv(
            tmp_path / f"k{i}.csv",
            SampleMotion(seen, all_tracked, truth.present),
            start_ticks=10_000_000,
        )
    # The mocap has markers, no joints: each knee and hip between a lateral and a medial
    # marker 6 cm apart (weights 1:1), the spine and shoulders as single markers.
    lateral = np.array([0.03, 0.0, 0.0])
    markers: dict[str, np.ndarray] = {}
    mapping: dict[str, object] = {}
    for j, name in enumerate(KINECT_V2.joints):
        if name.startswith(("Knee", "Hip")):
            markers[f"Subj:{name}_lat"] = joints[:, j] + lateral
            markers[f"Subj:{name}_med"] = joints[:, j] - lateral
            mapping[name] = {f"{name}_lat": 1, f"{name}_med": 1}
        else:
            markers[f"Subj:M_{name}"] = joints[:, j]
            mapping[name] = f"M_{name}"
    write_motive_csv(tmp_path / "take.csv", markers, rate_hz=30.0)
    session_dir = tmp_path / "s"
    create_session(
        session_dir,
        [("k0", tmp_path / "k0.csv"), ("k1", tmp_path / "k1.csv")],
        mocap=[("optitrack", tmp_path / "take.csv")],
    )
    # The Motive clock starts at 0, the Kinects' at 1 s: the manifest's offset aligns them.
    session = open_session(session_dir)
    spec = session.manifest.source("optitrack")
    session.manifest.with_source(
        replace(spec, joint_map=mapping, clock_offset_ns=1_000_000_000)
    ).save(session_dir)
    result = runner.invoke(app, ["evaluate", str(session_dir), "--methods", "average", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)["methods"]["average"]
    # Every evaluation joint 2 cm off, the mapped knees and hips included.
    assert abs(doc["mean_cm"] - 2.0) < 1e-3 and doc["std_cm"] < 1e-3
    assert abs(doc["per_joint_cm"]["KneeLeft"] - 2.0) < 1e-3
    assert abs(doc["per_joint_cm"]["HipRight"] - 2.0) < 1e-3
