"""Parquet export: every table equals its Arrow counterpart."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from typer.testing import CliRunner

from converters.arrow_file import ArrowReader
from kinlog.cli import app
from kinlog.session.directory import create_session
from kinlog.simulate.samples import wave_motion, write_azure_csv, write_kinect_csv

runner = CliRunner()


def test_parquet_round_trip_equals_arrow_outputs(tmp_path: Path) -> None:
    motion = wave_motion(40, n_bodies=2)
    write_kinect_csv(tmp_path / "a.csv", motion, start_ticks=22_002_000)
    write_azure_csv(tmp_path / "b.csv", motion)
    session = tmp_path / "s"
    create_session(session, [("a", tmp_path / "a.csv"), ("b", tmp_path / "b.csv")])
    out = tmp_path / "export"
    result = runner.invoke(app, ["export", str(session), "--parquet", str(out), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)["parquet"]
    for name in ("a", "b"):
        with ArrowReader(session / f"{name}.arrow") as reader:
            arrow = reader.read_all()
        parquet = pq.read_table(doc["sources"][name])
        assert parquet.equals(arrow) and parquet.schema.metadata == arrow.schema.metadata
    fused_arrow = tmp_path / "fused.arrow"
    assert runner.invoke(app, ["fuse", str(session), "-o", str(fused_arrow)]).exit_code == 0
    with ArrowReader(fused_arrow) as reader:
        assert pq.read_table(doc["fused"]).equals(reader.read_all())
    # Diagnostics hold NaN (no observation), which Table.equals counts as unequal.
    fuse_diag = pq.read_table(tmp_path / "fused.diagnostics.parquet")
    export_diag = pq.read_table(doc["diagnostics"])
    assert export_diag.schema == fuse_diag.schema
    for name in fuse_diag.schema.names:
        np.testing.assert_array_equal(
            np.array(export_diag[name].to_pylist(), dtype=float),
            np.array(fuse_diag[name].to_pylist(), dtype=float),
        )
    assert pq.read_table(doc["fused"]).num_rows == doc["frames"]
    result = runner.invoke(app, ["export", str(session)])
    assert result.exit_code == 1 and "nothing to export" in result.stderr
