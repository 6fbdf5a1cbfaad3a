"""Session editing (``session add``/``remove``, ``--orientations`` at create) and row
selection at conversion (``convert --start/--end/--body``), on the real files in
../shared/data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import tomli_w
from typer.testing import CliRunner

from converters.arrow_file import ArrowReader
from converters.schema import positions_array
from kinlog.cli import app
from kinlog.session.directory import open_session
from kinlog.simulate.samples import wave_motion, write_ntu

runner = CliRunner()


def run(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.stdout


def fails(*args: str) -> str:
    """A command that must fail with the one-line error; its message."""
    result = runner.invoke(app, list(args))
    assert result.exit_code == 1, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kinlog: error: "), lines
    return lines[0]


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file of a session directory (hidden ones too) and its bytes."""
    return {str(p.relative_to(directory)): p.read_bytes()
            for p in sorted(directory.rglob("*")) if p.is_file()}  # fmt: skip


def read(path: Path) -> pa.Table:
    with ArrowReader(path) as reader:
        return reader.read_all()


@pytest.fixture
def azure(shared_data: Path) -> Path:
    return shared_data / "azure-dual"


def test_create_with_orientations_equals_convert_with_them(azure: Path, tmp_path: Path) -> None:
    master = azure / "set01_master_positions_3d.csv"
    orientations = azure / "set01_master_orientations_3d.csv"
    run("session", "create", str(tmp_path / "s"), "--kinect", f"master={master}",
        "--kinect", f"sub={azure / 'set01_sub_positions_3d.csv'}",
        "--orientations", f"master={orientations}")  # fmt: skip
    run("convert", str(master), "--orientations", str(orientations), "--source", "master",
        "-o", str(tmp_path / "m.arrow"))  # fmt: skip
    stored, converted = read(tmp_path / "s" / "master.arrow"), read(tmp_path / "m.arrow")
    assert "orientations" in stored.schema.names and stored.equals(converted)
    quats = np.array(stored["orientations"].to_pylist(), dtype=float)
    assert np.isfinite(quats).all(axis=(1, 2)).sum() > 800  # most rows have their orientation
    assert "orientations" not in read(tmp_path / "s" / "sub.arrow").schema.names
    message = fails("session", "create", str(tmp_path / "t"), "--kinect", f"master={master}",
                    "--orientations", f"nobody={orientations}")  # fmt: skip
    assert "unknown source 'nobody'" in message and not (tmp_path / "t").exists()


def test_add_then_remove_sources(azure: Path, shared_data: Path, tmp_path: Path) -> None:
    session = tmp_path / "s"
    kinect_v2 = shared_data / "kinect-v2-csv" / "Ges01_wavehand.csv"
    run("session", "create", str(session), "--kinect", f"k2={kinect_v2}")
    run("session", "add", str(session), "--azure",
        f"master={azure / 'set01_master_positions_3d.csv'}",
        "--orientations", str(azure / "set01_master_orientations_3d.csv"))  # fmt: skip
    motive = shared_data / "optitrack" / "test_markers_enabled.csv"
    run("session", "add", str(session), "--mocap", f"vicon={motive}")
    opened = open_session(session)
    assert [(s.name, s.role, s.skeleton) for s in opened.manifest.sources] == [
        ("k2", "kinect", "kinect_v2"), ("master", "kinect", "azure_kinect"),
        ("vicon", "mocap", opened.manifest.source("vicon").skeleton)]  # fmt: skip
    assert opened.skeleton.name == "kinect_v2"  # a mixed rig fuses in Kinect v2
    assert "orientations" in opened.source("master")[1].schema.names
    assert opened.plan().grid.frames > 0  # the edited session syncs
    report = json.loads(run("inspect", str(session), "--json"))
    assert report["session"]["sources"]["master"]["file"] == "master.arrow"
    # remove: the mocap, then the reference (only with a new one), never the last Kinect
    run("session", "remove", str(session), "vicon")
    assert not (session / "vicon.arrow").exists()
    assert "is the reference" in fails("session", "remove", str(session), "k2")
    run("session", "remove", str(session), "k2", "--reference", "master")
    opened = open_session(session)
    assert opened.manifest.reference == "master" and len(opened.manifest.sources) == 1
    visible = sorted(p.name for p in session.iterdir() if not p.name.startswith("."))
    assert visible == ["master.arrow", "session.toml"]  # .kinlog/ holds caches only
    assert "last Kinect" in fails("session", "remove", str(session), "master")
    assert "no source 'ghost'" in fails("session", "remove", str(session), "ghost")


def test_failed_add_leaves_the_session_as_it_was(
    azure: Path, shared_data: Path, tmp_path: Path
) -> None:
    session = tmp_path / "s"
    master = azure / "set01_master_positions_3d.csv"
    run("session", "create", str(session), "--kinect", f"master={master}")
    before = snapshot(session)
    ntu = sorted((shared_data / "ntu").glob("*.skeleton"))[0]
    cut = tmp_path / "cut.csv"  # a truncated Azure CSV: the conversion fails mid-file
    cut.write_bytes(master.read_bytes()[: len(master.read_bytes()) // 2])
    bad_orientations = tmp_path / "o.csv"
    bad_orientations.write_text("not;an;orientation;file\n")
    for args, expected in [
        (("--azure", f"n={ntu}"), "not azure_kinect"),  # a Kinect v2 file as --azure
        (("--kinect", f"master={ntu}"), "already has a source 'master'"),
        (("--kinect", f"cut={cut}"), str(cut)),
        (("--azure", f"o={master}", "--orientations", str(bad_orientations)), "o.csv"),
        (("--mocap", f"m={shared_data / 'bvh'}"), ""),  # a folder: no format
        (("--kinect", "x"), "NAME=FILE"),
        (("--kinect", f"a={ntu}", "--mocap", f"b={ntu}"), "exactly one"),
    ]:
        assert expected in fails("session", "add", str(session), *args), args
        assert snapshot(session) == before, args  # nothing left behind, nothing changed
    # a mocap whose skeleton does not fuse is fine; a Kinect whose skeleton does not is not
    c3d = shared_data / "c3d" / "Vicon.c3d"
    assert "no Kinect model" in fails("session", "add", str(session), "--kinect", f"v={c3d}")
    assert snapshot(session) == before


def test_remove_the_reference_keeps_the_calibration(azure: Path, tmp_path: Path) -> None:
    """With a new reference every to_global is re-expressed in its frame: the transform
    between any two remaining sensors is unchanged."""
    turn = np.eye(4)
    turn[:3, :3] = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]
    turn[:3, 3] = [2.0, 0.1, 1.5]
    sub_pose = np.eye(4)
    sub_pose[:3, 3] = [0.5, 0.0, 0.0]
    calibration = tmp_path / "cal.toml"
    calibration.write_text(tomli_w.dumps({"sub": turn.tolist(), "third": sub_pose.tolist()}))
    csv = azure / "set01_sub_positions_3d.csv"
    run("session", "create", str(tmp_path / "s"), "--kinect",
        f"master={azure / 'set01_master_positions_3d.csv'}", "--kinect", f"sub={csv}",
        "--kinect", f"third={csv}", "--calibration", str(calibration))  # fmt: skip
    run("session", "remove", str(tmp_path / "s"), "master", "--reference", "sub")
    manifest = open_session(tmp_path / "s").manifest
    np.testing.assert_allclose(manifest.source("sub").to_global, np.eye(4), atol=1e-12)
    # third in sub's frame: inv(turn) @ sub_pose
    np.testing.assert_allclose(manifest.source("third").to_global,
                               np.linalg.inv(turn) @ sub_pose, atol=1e-12)  # fmt: skip


def test_convert_start_end_on_a_real_azure_file(azure: Path, tmp_path: Path) -> None:
    csv = azure / "set01_master_positions_3d.csv"
    run("convert", str(csv), "-o", str(tmp_path / "all.arrow"))
    full = read(tmp_path / "all.arrow")
    times = full.column("timestamp_ns").to_numpy()
    window = (times >= times[0] + 1_000_000_000) & (times < times[0] + 2_500_000_000)
    doc = json.loads(run("convert", str(csv), "--start", "1", "--end", "2.5", "-o",
                         str(tmp_path / "rel.arrow"), "--json"))  # fmt: skip
    relative = read(tmp_path / "rel.arrow")
    assert relative.equals(full.filter(pa.array(window)))
    assert 40 < relative.num_rows < 50  # 1.5 s at 30 Hz
    conversion = doc["sources"][0]["conversion"]
    assert conversion["rows"] == relative.num_rows
    early, late = times < times[0] + 10**9, times >= times[0] + 25 * 10**8
    assert conversion["dropped"] == {"before --start": early.sum(), "after --end": late.sum()}
    assert conversion["records"] == full.num_rows  # every row converted or dropped, with reason
    first = int(times[0])
    run("convert", str(csv), "--start", f"{first + 10**9}ns", "--end", f"{first + 25 * 10**8}ns",
        "-o", str(tmp_path / "abs.arrow"))  # fmt: skip
    assert read(tmp_path / "abs.arrow").equals(relative)
    assert "--start takes seconds" in fails("convert", str(csv), "--start", "soon", "-o",
                                            str(tmp_path / "x.arrow"))  # fmt: skip
    assert not (tmp_path / "x.arrow").exists()


def test_convert_body(azure: Path, tmp_path: Path) -> None:
    """The real Azure file has one body (id 1); a simulated NTU file has two (7 and 9)."""
    csv = azure / "set01_master_positions_3d.csv"
    run("convert", str(csv), "--body", "1", "-o", str(tmp_path / "one.arrow"))
    assert read(tmp_path / "one.arrow").num_rows == 862
    doc = json.loads(run("convert", str(csv), "--body", "0", "-o", str(tmp_path / "none.arrow"),
                         "--json"))  # fmt: skip
    assert doc["sources"][0]["conversion"]["dropped"] == {"other body (--body)": 862}
    write_ntu(tmp_path / "two.skeleton", wave_motion(20, n_bodies=2), body_ids=[7, 9])
    run("convert", str(tmp_path / "two.skeleton"), "-o", str(tmp_path / "both.arrow"))
    both = read(tmp_path / "both.arrow")
    run("convert", str(tmp_path / "two.skeleton"), "--body", "9", "--start", "0.1",
        "-o", str(tmp_path / "b9.arrow"))  # fmt: skip
    body9 = read(tmp_path / "b9.arrow")
    ids, times = both.column("body_id").to_numpy(), both.column("timestamp_ns").to_numpy()
    want = both.filter(pa.array((ids == 9) & (times >= times[0] + 10**8)))
    assert set(body9.column("body_id").to_pylist()) == {9} and 0 < body9.num_rows < 16
    np.testing.assert_array_equal(positions_array(body9), positions_array(want))
