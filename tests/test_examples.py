"""Every script in examples/ runs, as a user would run it, on a Kinect v2 and an Azure rig."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from kinlog.simulate.samples import wave_motion, write_azure_csv

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
AZURE_DUAL = ROOT.parent / "shared" / "data" / "azure-dual"


def run(*args: str) -> str:
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_fuse_two_kinects_then_read_the_export_with_pandas(tmp_path: Path) -> None:
    pytest.importorskip("pandas")
    out = run(str(EXAMPLES / "fuse_two_kinects.py"), str(tmp_path / "ex"))
    assert "grid: 300 frames at 30.0 Hz" in out and "fused 300 frames of 25 joints" in out
    out = run(str(EXAMPLES / "read_export_with_pandas.py"), str(tmp_path / "ex" / "session"))
    assert "fused: 300 frames of 25 joints (kinect_v2)" in out and "KneeLeft" in out
    assert (tmp_path / "ex" / "session" / "parquet" / "diagnostics.parquet").is_file()


def test_examples_on_generated_azure_kinect_files(tmp_path: Path) -> None:
    pytest.importorskip("pandas")
    files = []
    for i in range(2):
        path = tmp_path / f"azure{i}.csv"
        write_azure_csv(path, wave_motion(120, seed=5, noise_seed=i))
        files += ["--kinect", f"azure{i}={path}"]
    out = run(str(EXAMPLES / "fuse_two_kinects.py"), str(tmp_path / "az"), *files)
    assert "fused 120 frames of 32 joints" in out and "azure1: median noise" in out
    out = run(str(EXAMPLES / "read_export_with_pandas.py"), str(tmp_path / "az" / "session"))
    assert "of 32 joints (azure_kinect)" in out and "KNEE_LEFT" in out and "HEAD" in out


@pytest.mark.skipif(not AZURE_DUAL.is_dir(), reason="../shared/data/azure-dual not present")
def test_examples_on_the_real_dual_azure_kinect_take(tmp_path: Path) -> None:
    pytest.importorskip("pandas")
    master = AZURE_DUAL / "set01_master_positions_3d.csv"
    sub = AZURE_DUAL / "set01_sub_positions_3d.csv"
    out = run(str(EXAMPLES / "fuse_two_kinects.py"), str(tmp_path / "real"),
              "--kinect", f"master={master}", "--kinect", f"sub={sub}")  # fmt: skip
    assert "of 32 joints" in out and "sub: median noise" in out
    out = run(str(EXAMPLES / "read_export_with_pandas.py"), str(tmp_path / "real" / "session"))
    assert "(azure_kinect)" in out and "WRIST_RIGHT" in out


def test_every_example_is_tested() -> None:
    tested = {"fuse_two_kinects.py", "read_export_with_pandas.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested
