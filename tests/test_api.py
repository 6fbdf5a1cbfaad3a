"""The notebook API: kinlog.open_session(...).fuse/evaluate/record, light to import."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import kinlog
from converters.arrow_file import ArrowReader
from converters.schema import positions_array, tracking_array
from kinlog.cli import app
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.writer import simulate_session


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("api") / "kick"
    simulate_session(directory, builtin_motion("kick", 6.0, 1), seed=1)
    return directory


def test_import_kinlog_loads_no_pipeline() -> None:
    code = (
        "import sys, kinlog; heavy = [m for m in ('numpy', 'pyarrow', 'scipy', 'rerun') "
        "if m in sys.modules]; print(heavy)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_fuse_in_memory_matches_the_written_fused_stream(simulated: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    capture = kinlog.open_session(simulated)
    fused = capture.fuse("default")
    out = tmp_path / "fused.arrow"
    result = CliRunner().invoke(app, ["fuse", str(simulated), "-o", str(out), "--no-diagnostics"])
    assert result.exit_code == 0, result.output
    with ArrowReader(out) as reader:
        table = reader.read_all()
    written = positions_array(table)
    assert fused.position.shape == (table.num_rows, len(capture.joints), 3)
    np.testing.assert_allclose(fused.position, written, rtol=0, atol=1e-6)  # float32 on disk
    np.testing.assert_array_equal(fused.tracking_state, tracking_array(table))
    assert fused.to_arrow().num_rows == table.num_rows
    assert isinstance(fused.to_arrow(), pa.Table)


def test_diagnostics_only_on_request_and_shaped_per_sensor(simulated: Path) -> None:
    capture = kinlog.open_session(simulated)
    assert capture.fuse("centre").diagnostics == {}
    fused = capture.fuse("default", diagnostics=True)
    n, s, j = len(fused), len(capture.sensors), len(capture.joints)
    assert fused.diagnostics["noise"].shape == (n, s, j)
    assert fused.diagnostics["fast"].shape == (n, j)
    # an observation with a finite noise exists exactly where some sensor saw the joint
    seen = np.isfinite(fused.diagnostics["noise"]).any(axis=1)
    assert ((fused.tracking_state == 2) <= seen).all()


def test_to_pandas_is_the_same_numbers_in_long_form(simulated: Path) -> None:
    pytest.importorskip("pandas")
    fused = kinlog.open_session(simulated).fuse("average")
    df = fused.to_pandas()
    assert len(df) == len(fused) * len(fused.joints)
    head = df[df["joint"] == "Head"]
    np.testing.assert_array_equal(head[["x", "y", "z"]].to_numpy(), fused.joint("Head"))
    assert head["time_s"].iloc[0] == 0.0
    assert np.all(np.diff(head["t_ns"].to_numpy()) > 0)


def test_evaluate_and_record_from_python(simulated: Path, tmp_path: Path) -> None:
    capture = kinlog.open_session(simulated)
    evaluation = capture.evaluate(["default", "centre"])
    means = {m: r.overall.mean_cm for m, r in evaluation.methods.items()}
    assert means["default"] < means["centre"]  # five sensors beat the centre one alone
    summary = capture.record(tmp_path / "kick.rrd", ["default"])
    assert summary.path is not None and summary.path.stat().st_size > 0
    assert not (simulated / "kick.rrd").exists()  # nothing written where it was not asked
