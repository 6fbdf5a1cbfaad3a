"""The CLI end to end on real files: convert + inspect --json, errors in one line, exit 1."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from kinlog.cli import app

runner = CliRunner()

REAL = [
    ("ntu", "S001C001P001R001A001.skeleton", 103, 103, 1),
    ("ntu", "S001C001P001R001A011.skeleton", None, None, 1),
    ("ntu", "S002C001P003R001A003.skeleton", None, None, 1),
    ("kinect-v2-csv", "KinectReader_joints.csv", 371, 371, 1),
    ("kinect-v2-csv", "Ges01_wavehand.csv", 154, 154, 1),
    ("azure-dual", "set01_master_positions_3d.csv", 862, 862, 1),
    ("azure-dual", "set01_sub_positions_3d.csv", 943, 943, 1),
]


def _count_lines(path: Path) -> int:
    return sum(1 for line in path.read_text().splitlines() if line.strip())


@pytest.mark.parametrize(("folder", "name", "rows", "frames", "bodies"), REAL)
def test_convert_then_inspect_json(
    shared_data: Path, tmp_path: Path, folder: str, name: str, rows: int | None,
    frames: int | None, bodies: int,
) -> None:  # fmt: skip
    src = shared_data / folder / name
    out = tmp_path / "out.arrow"
    result = runner.invoke(app, ["convert", str(src), "-o", str(out), "--json"])
    assert result.exit_code == 0, result.output
    converted = json.loads(result.stdout)
    result = runner.invoke(app, ["inspect", str(out), "--json"])
    assert result.exit_code == 0, result.output
    inspected = json.loads(result.stdout)
    (a,), (b,) = converted["sources"], inspected["sources"]
    if folder == "ntu":  # rows are bodies; the header's frame count bounds frames
        header_frames = int(src.read_text().split("\n", 1)[0])
        assert b["conversion"]["records"] == header_frames
        assert b["rate_hz"] == pytest.approx(30.0)
    else:  # one row per data line, and one frame per distinct timestamp (first field)
        lines = [ln for ln in src.read_text().splitlines() if ln.strip()]
        data = lines[1:] if folder == "azure-dual" else lines
        assert a["rows"] == b["rows"] == len(data)
        stamps = sorted({int(ln.split(";" if folder == "azure-dual" else ",")[0]) for ln in data})
        assert b["frames"] == len(stamps)
        ticks_per_s = 1e6 if folder == "azure-dual" else 1e7
        assert b["duration_s"] == pytest.approx((stamps[-1] - stamps[0]) / ticks_per_s)
    if rows is not None:
        assert (b["rows"], b["frames"], b["bodies"]) == (rows, frames, bodies)
    shares = next(iter(b["joints"].values()))
    assert sum(shares.values()) == pytest.approx(1.0)


def test_kinect_csv_gaps_are_reported(shared_data: Path) -> None:
    src = shared_data / "kinect-v2-csv" / "KinectReader_joints.csv"
    doc = json.loads(runner.invoke(app, ["inspect", str(src), "--json"]).stdout)
    (s,) = doc["sources"]
    ticks = [int(line.split(",", 1)[0]) for line in src.read_text().splitlines()]
    steps = [b - a for a, b in itertools.pairwise(ticks)]
    expected = sum(1 for d in steps if d > 1.5 * sorted(steps)[len(steps) // 2])
    assert len(s["gaps"]) == expected > 0
    assert s["rate_hz"] == pytest.approx(30.0, abs=0.5)
    assert s["duration_s"] == pytest.approx((ticks[-1] - ticks[0]) / 1e7)


def test_azure_with_orientations(shared_data: Path, tmp_path: Path) -> None:
    folder = shared_data / "azure-dual"
    out = tmp_path / "m.arrow"
    result = runner.invoke(app, ["convert", str(folder / "set01_master_positions_3d.csv"),
                                 "--orientations", str(folder / "set01_master_orientations_3d.csv"),
                                 "-o", str(out), "--source", "master", "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["dropped"] == {"orientation row with no position row": 56}
    assert doc["sources"][0]["name"] == "master"


def test_bad_input_is_one_line_and_exit_1(tmp_path: Path) -> None:
    bad = tmp_path / "bad.skeleton"
    bad.write_text("2\n1\n1 0 0 0 0 0 0 0 0 2\n25\n0 0 0\n")
    out = tmp_path / "out.arrow"
    result = runner.invoke(app, ["convert", str(bad), "-o", str(out)])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "line 6: file ends" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.skeleton"]
    result = runner.invoke(app, ["inspect", str(tmp_path / "missing.csv")])
    assert result.exit_code == 1 and "cannot read" in result.stderr


def test_demo_simulates_evaluates_and_records(tmp_path: Path, monkeypatch) -> None:
    """The README's main job, shortened: every method scored on every built-in motion,
    demo.rrd written in the current directory, and a rerun replaces the earlier sessions."""
    monkeypatch.chdir(tmp_path)
    args = ["demo", "--duration", "2", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert set(doc["methods"]) >= {"default", "paper", "centre", "average", "confidence_average"}
    assert all(m["mean_cm"] is not None for m in doc["methods"].values())
    assert (tmp_path / "demo.rrd").stat().st_size > 0
    assert sorted(p.name for p in (tmp_path / "kinlog-demo").iterdir()) == sorted(
        ["walk_circle", "spin", "cross_arms", "kick", "punch"]
    )
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and json.loads(again.stdout) == doc  # seeded: the same numbers
    (tmp_path / "kinlog-demo" / "spin" / "truth").rename(tmp_path / "elsewhere")
    refused = runner.invoke(app, args)
    assert refused.exit_code == 1 and "not an earlier demo session" in refused.stderr
