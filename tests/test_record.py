"""The .rrd read back with rerun's RrdReader equals the fusion results, frame by frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rrd_helpers import read_rrd
from typer.testing import CliRunner

from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.record.recorder import RecordOptions, record_session
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import wave_motion, write_kinect_csv

runner = CliRunner()
N_FRAMES = 90


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three sensors seeing one motion (the third drops a stretch), identity extrinsics."""
    tmp = tmp_path_factory.mktemp("rec")
    inputs = []
    for i in range(3):
        frames = [k for k in range(N_FRAMES) if i != 2 or not 30 <= k < 45]
        write_kinect_csv(tmp / f"k{i}.csv", wave_motion(N_FRAMES, seed=4, noise_seed=i),
                         frames=frames)  # fmt: skip
        inputs.append((f"k{i}", tmp / f"k{i}.csv"))
    create_session(tmp / "session", inputs)
    return tmp / "session"


def truth_of(session_dir: Path):
    """A stand-in truth at grid times: the motion with other noise, frame k at k/30 s."""
    session = open_session(session_dir)
    start = session.plan().grid.anchor_ns

    def truth(t_ns: np.ndarray) -> np.ndarray:
        k = np.rint((t_ns - start) / (1e9 / 30)).astype(int)
        out = np.full((len(t_ns), 25, 3), np.nan)
        ok = (k >= 0) & (k < N_FRAMES)
        out[ok] = wave_motion(N_FRAMES, seed=4, noise_seed=99).positions[k[ok], 0]
        return out

    return truth


def test_rrd_holds_every_intermediate_frame_by_frame(session_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.rrd"
    truth = truth_of(session_dir)
    summary = record_session(open_session(session_dir), out,
                             RecordOptions(methods=("default", "average")), truth)  # fmt: skip
    assert summary.frames == N_FRAMES and out.stat().st_size == summary.bytes
    expected = [r for _, r in open_session(session_dir).fuse("default")]
    average = [r for _, r in open_session(session_dir).fuse("average")]
    groups = list(open_session(session_dir).frames())
    columns, static, blueprints = read_rrd(out)
    assert blueprints == 1
    sensors = ["k0", "k1", "k2"]
    for quantity in ("d2", "likelihood", "vote", "likelihood_noise", "noise", "theta"):
        for s, sensor in enumerate(sensors):
            entity = columns[f"/fusion/{quantity}/{sensor}"]
            assert entity["frame"] == list(range(N_FRAMES))
            logged = np.array(entity["Scalars:scalars"], dtype=float)
            want = np.array([getattr(r, quantity)[s] for r in expected], dtype=float)
            np.testing.assert_array_equal(logged, want)
    swapped = np.array(columns["/fusion/swapped/k1"]["Scalars:scalars"], dtype=float)
    np.testing.assert_array_equal(swapped[:, 0], [r.swapped[1] for r in expected])
    tracking = np.array(columns["/fusion/tracking_state/k2"]["Scalars:scalars"])
    np.testing.assert_array_equal(tracking, [g.tracking_state[2] for g in groups])
    fast = np.array(columns["/fusion/fast"]["Scalars:scalars"])
    np.testing.assert_array_equal(fast, [r.fast for r in expected])
    innovation = np.array(columns["/fusion/innovation"]["Scalars:scalars"], dtype=float)
    np.testing.assert_allclose(innovation, [np.linalg.norm(r.innovation, axis=1)
                                            for r in expected])  # fmt: skip
    # Fused skeletons: every joint's position, as float32 points, with its keypoint id.
    fused = columns["/world/fused/skeleton"]
    for k in (0, 40, N_FRAMES - 1):
        assert fused["Points3D:keypoint_ids"][k] == list(range(25))
        np.testing.assert_allclose(fused["Points3D:positions"][k], expected[k].position,
                                   rtol=1e-6)  # fmt: skip
    avg = columns["/world/methods/average/skeleton"]["Points3D:positions"]
    np.testing.assert_allclose(avg[10], average[10].position, rtol=1e-6)
    # The sensor that dropped frames 30-44 has no points there, and all 25 elsewhere.
    k2 = columns["/world/k2/skeleton"]["Points3D:keypoint_ids"]
    assert [len(ids) for ids in k2[30:45]] == [0] * 15
    assert len(k2[29]) == int(groups[29].valid[2].sum())
    # Errors against the truth, cm, one series per joint plus the mean of the 16.
    truth = truth_of(session_dir)(np.array([g.t_ns for g in groups]))
    error = np.array(columns["/error/default"]["Scalars:scalars"], dtype=float)
    by_hand = 100 * np.sqrt(((np.array([r.position for r in expected]) - truth) ** 2).sum(-1))
    np.testing.assert_allclose(error[:, :25], by_hand, rtol=1e-9)
    np.testing.assert_allclose(error[:, 25], by_hand[:, list(KINECT_V2.evaluation)].mean(1))
    # Static setup: coordinates and annotation context, camera poses, series names.
    assert {"/world", "/world/k0/camera", "/fusion/d2/k0", "/error/default"} <= static
    for entity in ("/fusion/d2/k0", "/world/fused/skeleton", "/error/average"):
        assert {"frame", "time"} <= set(columns[entity])
    time_ns = np.array(columns["/fusion/d2/k0"]["time"])
    assert time_ns[0] == 0 and np.allclose(np.diff(time_ns), 1e9 / 30, atol=1)


def test_record_cli_options(session_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "d.rrd"
    args = ["record", str(session_dir), "-o", str(out), "--decimate", "3", "--no-diagnostics",
            "--methods", "centre,average", "--json"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    columns, _, _ = read_rrd(out)
    assert not [e for e in columns if e.startswith("/fusion")]
    assert columns["/world/fused/skeleton"]["frame"] == list(range(0, N_FRAMES, 3))
    assert "/world/methods/centre/skeleton" in columns
    result = runner.invoke(app, ["record", str(session_dir), "-o", str(out), "--methods", "nope"])
    assert result.exit_code == 1 and "unknown method 'nope'" in result.stderr


def test_record_logs_error_against_the_session_mocap(tmp_path: Path) -> None:
    """A session with a mocap source gets error/<method>: the sensors see the truth plus
    a known constant 2 cm offset along x, so every joint's error is 2 cm."""
    truth = wave_motion(N_FRAMES, seed=4, noise_seed=0)
    shifted = truth.positions + np.array([0.02, 0.0, 0.0])
    for i in range(2):
        write_kinect_csv(
            tmp_path / f"k{i}.csv",
            type(truth)(shifted, np.full_like(truth.tracking_state, 2), truth.present),
        )
    write_kinect_csv(tmp_path / "mocap.csv", truth)
    create_session(
        tmp_path / "s",
        [(f"k{i}", tmp_path / f"k{i}.csv") for i in range(2)],
        mocap=[("mocap", tmp_path / "mocap.csv")],
    )
    out = tmp_path / "m.rrd"
    result = runner.invoke(
        app, ["record", str(tmp_path / "s"), "-o", str(out), "--methods", "average"]
    )
    assert result.exit_code == 0, result.output
    columns, _, _ = read_rrd(out)
    error = np.array(columns["/error/average"]["Scalars:scalars"], dtype=float)
    # The CSV clock ticks at 333333 x 100 ns, the grid at 1/30 s: by the last frame the grid
    # is 3 us past the last mocap sample, outside its span, so that frame has no truth.
    assert np.isnan(error[-1]).all() and np.isfinite(error[:-1]).all()
    np.testing.assert_allclose(error[:-1], 2.0, atol=1e-3)  # cm: mean of two shifted views
    assert "/world/mocap/skeleton" in columns
