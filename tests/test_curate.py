"""Curation: metrics against hand-counted values, a generated corpus on a 2-process Dask
cluster with an interruption and a rerun, a worker death, the real files in ../shared/data, the
CLI on an existing cluster (``--scheduler``), and resuming after files change.

The unit-level runs share one in-process cluster (threads, started once per module); the
must-show run and the worker death use one cluster of two real worker processes.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from distributed import Client, LocalCluster, wait
from typer.testing import CliRunner

from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.curate.cluster import dask_client
from kinlog.curate.items import FILE, SUFFIXES, Item
from kinlog.curate.run import curate, curate_item, result_of
from kinlog.curate.store import METADATA_KEY, parts_dir
from kinlog.session.directory import create_session
from kinlog.simulate.samples import (
    SampleMotion,
    wave_motion,
    write_azure_csv,
    write_azure_json,
    write_kinect_csv,
    write_motive_csv,
    write_ntu,
)

runner = CliRunner()
KNEES_AND_BELOW = ["Knee", "Ankle", "Foot"]


@pytest.fixture(scope="module")
def threads() -> Iterator[Client]:
    """An in-process cluster (one worker thread) on TCP, so ``--scheduler`` can reach it."""
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      dashboard_address=":0") as cluster, Client(cluster) as client:  # fmt: skip
        yield client


@pytest.fixture(scope="module")
def processes() -> Iterator[Client]:
    """The default local cluster of kinlog.curate with two real worker processes."""
    with dask_client(workers=2) as client:
        yield client


def file_item(path: Path) -> Item:
    return Item(FILE, path, path.name)


def measured(path: Path) -> dict:
    result = curate_item(file_item(path), None, None)
    assert result.rows is not None and len(result.rows) == 1
    row = result.rows[0]
    assert row.get("error") is None, row["error"]
    return row


def swap_sides(motion: SampleMotion, frames: slice, stems: list[str]) -> None:
    """Exchange the left and right labels of the joints named ``<stem>Left/Right``."""
    for stem in stems:
        left, right = KINECT_V2.index(f"{stem}Left"), KINECT_V2.index(f"{stem}Right")
        pos = motion.positions[frames, 0]
        pos[:, [left, right]] = pos[:, [right, left]]


def test_gaps_duplicates_and_swaps_match_hand_counts(tmp_path: Path) -> None:
    """An Azure CSV (it has body ids: a KinectReader CSV reads a repeated timestamp as more
    bodies) of 60 frames: 20-22 and 40 dropped (2 gaps, 4 frames), frame 10 written three
    times (2 duplicates); legs swapped in 30-32 (events at 30 and 33), the whole body mirrored
    in 45-46 (the torso's lateral axis reverses at 45 and 47): 4 swap events."""
    motion = wave_motion(60, seed=4)
    swap_sides(motion, slice(30, 33), KNEES_AND_BELOW)
    swap_sides(motion, slice(45, 47), [j.removesuffix("Left") for j in KINECT_V2.joints
                                       if j.endswith("Left")])  # fmt: skip
    frames = [k for k in range(60) if k not in (20, 21, 22, 40)]
    frames[10:11] = [10, 10, 10]
    write_azure_csv(tmp_path / "k.csv", motion, frames=frames)
    row = measured(tmp_path / "k.csv")
    assert (row["rows"], row["frames"]) == (58, 56)
    assert (row["gaps"], row["dropped_frames"], row["duplicated_frames"]) == (2, 4, 2)
    assert row["dropped_share"] == pytest.approx(4 / 60)
    assert row["duration_s"] == pytest.approx(59 / 30, abs=1e-6)
    assert row["rate_hz"] == pytest.approx(30.0, rel=1e-3)
    assert row["swap_events"] == 4
    assert (row["bodies"], row["body_id_changes"]) == (1, 0)
    # The mirrored frames move most joints by up to half a metre in a frame: jittery too.
    assert row["flags"] == ["many_gaps", "jittery", "swaps"]
    shares = np.array(row["joint_tracked"]) + row["joint_inferred"] + row["joint_missing"]
    np.testing.assert_allclose(shares, 1.0)


def test_the_main_body_handing_over_is_one_id_change(tmp_path: Path) -> None:
    """Two bodies, the first present in frames 0-29, the second in 30-59, then the first
    again in 60-89 while the second stays: the main body changes twice (the first has the
    most rows, so from frame 60 it is the main body again)."""
    motion = wave_motion(90, n_bodies=2, seed=5)
    motion.present[:] = False
    motion.present[:30, 0] = motion.present[60:, 0] = True
    motion.present[30:, 1] = True
    write_ntu(tmp_path / "two.skeleton", motion)
    row = measured(tmp_path / "two.skeleton")
    assert (row["bodies"], row["body_id_changes"], row["rows"]) == (2, 2, 120)


def test_jitter_of_a_parabola_and_bone_cv_of_a_breathing_skeleton(tmp_path: Path) -> None:
    """Every joint falling at 2 m/s^2 has jitter 2 m/s^2 and rigid bones (CV 0); a skeleton
    scaled by 1.0 and 1.1 on alternate frames has every bone's CV 0.05 / 1.05."""
    motion = wave_motion(60, seed=6)
    motion.tracking_state[:] = 2
    rest = motion.positions[0, 0].copy()
    t = np.arange(60) / 30.0
    motion.positions[:, 0] = rest + np.outer(-0.5 * 2.0 * t**2, [0, 1, 0])[:, None, :]
    write_kinect_csv(tmp_path / "fall.csv", motion)
    fall = measured(tmp_path / "fall.csv")
    assert fall["jitter_ms2"] == pytest.approx(2.0, rel=0.02)
    assert fall["bone_cv"] == pytest.approx(0.0, abs=1e-4)
    scale = np.where(np.arange(60) % 2, 1.1, 1.0)[:, None, None]
    motion.positions[:, 0] = rest[0] + scale * (rest - rest[0])
    write_kinect_csv(tmp_path / "breathe.csv", motion)
    breathe = measured(tmp_path / "breathe.csv")
    assert breathe["bone_cv"] == pytest.approx(0.05 / 1.05, rel=1e-3)
    assert "bone_unstable" not in breathe["flags"] and "jittery" in breathe["flags"]


def build_corpus(root: Path) -> Path:
    """Two sessions (two Kinect v2 CSVs with a mocap; one Azure CSV), four raw files of four
    formats, a truncated NTU file, a byte-identical copy, an Azure .mkv and a README."""
    inputs, corpus = root / "inputs", root / "corpus"
    inputs.mkdir()
    for i in range(2):
        write_kinect_csv(inputs / f"k{i}.csv", wave_motion(60, seed=3, noise_seed=i),
                         start_ticks=0)  # fmt: skip
    mocap = wave_motion(60, seed=3, noise_seed=9)
    points = {name: mocap.positions[:, 0, j] for j, name in enumerate(KINECT_V2.joints)}
    write_motive_csv(inputs / "vicon.csv", points, rate_hz=30.0)
    create_session(corpus / "sessions" / "lab1", [("k0", inputs / "k0.csv"),
                                                  ("k1", inputs / "k1.csv")],
                   [("vicon", inputs / "vicon.csv")])  # fmt: skip
    write_azure_csv(inputs / "az.csv", wave_motion(45, seed=8))
    create_session(corpus / "sessions" / "lab2", [("az", inputs / "az.csv")])
    (corpus / "ntu").mkdir()
    write_ntu(corpus / "ntu" / "a.skeleton", wave_motion(40, n_bodies=2, seed=1))
    text = (corpus / "ntu" / "a.skeleton").read_text()
    (corpus / "ntu" / "broken.skeleton").write_text(text[: len(text) // 3])
    (corpus / "other").mkdir()  # after ntu/ in path order: the copy, not the original
    shutil.copyfile(corpus / "ntu" / "a.skeleton", corpus / "other" / "a.skeleton")
    write_kinect_csv(corpus / "wave.csv", wave_motion(20, seed=2))
    write_azure_json(corpus / "body.json", wave_motion(50, seed=2))
    (corpus / "take.mkv").write_bytes(b"\x1a\x45\xdf\xa3 not really")
    (corpus / "README.md").write_text("notes\n")
    (corpus / ".hidden.csv").write_text("ignored\n")
    return corpus


ITEMS = ["body.json", "ntu/a.skeleton", "ntu/broken.skeleton", "other/a.skeleton",
         "sessions/lab1", "sessions/lab2", "take.mkv", "wave.csv"]  # fmt: skip


class Interrupt(Exception):
    """Raised by the progress callback to stop a run after some items."""


def test_corpus_on_two_processes_interrupted_then_rerun(processes: Client, tmp_path: Path):
    corpus = build_corpus(tmp_path)
    report = tmp_path / "out" / "report.parquet"

    def stop_after_three(done: int, total: int) -> None:
        assert total == len(ITEMS)
        if done == 3:
            raise Interrupt

    with pytest.raises(Interrupt):
        curate(corpus, report, processes, progress=stop_after_three)
    assert not report.exists()
    saved = pq.read_table(parts_dir(report)).column("path").unique().to_pylist()
    assert len(saved) == 3
    rerun_start = datetime.now(UTC)
    result = curate(corpus, report, processes)
    assert (result.items, result.computed, result.unchanged) == (len(ITEMS), 5, 3)
    assert not parts_dir(report).exists()
    rows = {r["item_id"]: r for r in pq.read_table(report).to_pylist()}
    assert sorted({r["path"] for r in rows.values()}) == ITEMS
    assert len(rows) == len(ITEMS) + 2  # lab1 has three sources
    for row in rows.values():
        assert (row["computed_at"] < rerun_start) == (row["path"] in saved), row["item_id"]
    assert_corpus_rows(rows)
    assert result.skipped == ["README.md"]
    assert (result.errors, result.duplicates) == (2, 1)


def assert_corpus_rows(rows: dict[str, dict]) -> None:
    """What the generated corpus's report says, item by item."""
    broken = rows["ntu/broken.skeleton"]
    assert broken["flags"] == ["error"] and "broken.skeleton" in broken["error"]
    assert broken["sha256"] is not None and broken["rows"] is None
    assert "offline_processor" in rows["take.mkv"]["error"]
    copy = rows["other/a.skeleton"]
    assert copy["duplicate_of"] == "ntu/a.skeleton" and "duplicate" in copy["flags"]
    assert copy["sha256"] == rows["ntu/a.skeleton"]["sha256"]
    assert rows["ntu/a.skeleton"]["duplicate_of"] is None
    assert rows["ntu/a.skeleton"]["bodies"] == 2
    k0, k1, vicon = (rows[f"sessions/lab1#{s}"] for s in ("k0", "k1", "vicon"))
    assert k0["disagreement_m"] is None and 0 < k1["disagreement_m"] < 0.02
    assert 0 < k0["mocap_error_cm"] == k1["mocap_error_cm"] < 3.0
    assert vicon["role"] == "mocap" and vicon["mocap_error_cm"] is None
    assert vicon["joint_tracked"] is None and vicon["tracked_share"] == 1.0  # a marker set
    assert len({k0["sha256"], k1["sha256"], vicon["sha256"]}) == 1
    azure = rows["sessions/lab2#az"]
    assert azure["skeleton"] == "azure_kinect" and len(azure["joint_tracked"]) == 25
    assert rows["body.json"]["format"] == "azure_kinect_json"
    worst = sorted(rows.values(), key=lambda r: -r["badness"])
    assert {r["item_id"] for r in worst[:2]} == {"ntu/broken.skeleton", "take.mkv"}


def test_a_worker_death_becomes_an_error_row(processes: Client, tmp_path: Path) -> None:
    """A task that kills its worker (as a segfaulting converter would) is retried once, then
    its future holds KilledWorker: an error row without sha256, so the next run retries."""

    def segfault(item: Item, previous: str | None, rrd_dir: Path | None) -> None:
        os.kill(os.getpid(), signal.SIGSEGV)

    item = file_item(tmp_path / "crash.skeleton")
    future = processes.submit(segfault, item, None, None, pure=False)
    wait(future)
    result = result_of(future, item)
    assert result.sha256 is None and result.rows is not None
    [row] = result.rows
    assert row["flags"] == ["error"] and "KilledWorker" in row["error"]
    assert "task failed on its worker" in row["error"]


READABLE_REAL = {
    "ntu/S001C001P001R001A001.skeleton", "ntu/S001C001P001R001A011.skeleton",
    "ntu/S002C001P003R001A003.skeleton", "kinect-v2-csv/Ges01_wavehand.csv",
    "kinect-v2-csv/KinectReader_joints.csv", "azure-dual/set01_master_positions_3d.csv",
    "azure-dual/set01_sub_positions_3d.csv", "optitrack/test_markers_enabled.csv",
    "bvh/npybvh_cmu_example.bvh", "bvh/pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh", "c3d/Vicon.c3d",
}  # fmt: skip
UNREADABLE_REAL = {"azure-dual/config.json", "azure-dual/set01_master_orientations_3d.csv",
                   "azure-dual/set01_sub_orientations_3d.csv"}  # fmt: skip


def test_real_files_curate_into_one_report(threads: Client, shared_data: Path, tmp_path: Path):
    """Every file is a row or skipped, by its suffix (the registry's, as converters grow): the
    files converters read are measured rows, the ones of capture suffixes they do not read
    (orientation CSVs, a JSON config) error rows; the rest (README, YAML) are listed skipped."""
    result = curate(shared_data, tmp_path / "real.parquet", threads)
    table = pq.read_table(result.report)
    rows = {r["path"]: r for r in table.to_pylist()}
    files = {p.relative_to(shared_data).as_posix() for p in shared_data.rglob("*") if p.is_file()}
    items = {f for f in files if Path(f).suffix.lower() in SUFFIXES}
    assert set(rows) == items and set(result.skipped) == files - items
    assert {"README.md", "ros2/talker_db3/metadata.yaml"} <= set(result.skipped)
    readable = {p for p, r in rows.items() if r["error"] is None}
    assert readable.issuperset(READABLE_REAL)
    assert (set(rows) - readable).issuperset(UNREADABLE_REAL)
    companions = {p for p in set(rows) - readable if p.endswith("_orientations_3d.csv")}
    assert companions  # the Azure orientation CSVs sit beside their positions files
    assert all(rows[p]["flags"] == ["companion"] for p in companions)
    assert all(rows[p]["flags"] == ["error"] for p in set(rows) - readable - companions)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    assert meta["skipped"] == result.skipped and meta["joints"] == list(KINECT_V2.joints)
    for path in readable:
        row = rows[path]
        assert row["rows"] > 0 and row["duration_s"] > 0 and 0 < row["tracked_share"] <= 1
    kinect = [rows[p] for p in readable if rows[p]["skeleton"] in ("kinect_v2", "azure_kinect")]
    assert len(kinect) == 7 and all(0 < r["jitter_ms2"] < 50 for r in kinect)
    assert all(r["swap_events"] == 0 and r["bone_cv"] < 0.1 for r in kinect)
    text = result.summary.read_text()
    # The Azure orientation CSVs are companions of their positions files, not error rows.
    orientations = {p for p in rows if p.endswith("_orientations_3d.csv")}
    assert len(orientations) == 2
    assert f"| error | {len(rows) - len(readable) - len(orientations)} |" in text
    assert "- 2 companion files" in text, text
    for path in orientations:
        partner = path.replace("_orientations_3d.csv", "_positions_3d.csv")
        assert f"- `{path}` belongs to `{partner}`" in text
    assert "![flags](real_plots/flags.png)" in text
    assert (tmp_path / "real_plots" / "tracked_share.png").stat().st_size > 1000


def test_cli_on_an_existing_scheduler_with_recordings(threads: Client, tmp_path: Path) -> None:
    motion = wave_motion(30, seed=2)
    write_kinect_csv(tmp_path / "k.csv", motion)
    create_session(tmp_path / "corpus" / "s", [("k", tmp_path / "k.csv")])
    write_ntu(tmp_path / "corpus" / "n.skeleton", motion)
    address = threads.scheduler.address
    args = ["curate", str(tmp_path / "corpus"), "-o", str(tmp_path / "r.parquet"),
            "--scheduler", address, "--rrd-dir", str(tmp_path / "rrd"), "--json"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert (doc["items"], doc["rows"], doc["computed"], doc["errors"]) == (2, 2, 2, 0)
    rows = {r["item_id"]: r for r in pq.read_table(doc["report"]).to_pylist()}
    assert rows["s#k"]["rrd"] == str(tmp_path / "rrd" / "s.rrd")
    assert (tmp_path / "rrd" / "s.rrd").stat().st_size > 0 and rows["n.skeleton"]["rrd"] is None
    result = runner.invoke(app, args[:-1])
    assert result.exit_code == 0 and "0 measured, 2 unchanged" in result.stdout


@pytest.mark.parametrize(
    ("extra", "words"),
    [(["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--workers sizes a local cluster"),
     (["--workers", "0"], "--workers must be at least 1")],
)  # fmt: skip
def test_cli_errors_are_one_line(tmp_path: Path, extra: list[str], words: str) -> None:
    result = runner.invoke(app, ["curate", str(tmp_path), "-o", str(tmp_path / "r.parquet"),
                                 *extra])  # fmt: skip
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 1 and len(lines) == 1
    assert lines[0].startswith(f"kinlog: error: {words}")


def test_rerun_recomputes_changed_items_and_drops_removed_ones(threads: Client, tmp_path: Path):
    """The report inside the corpus: its own files are neither items nor skipped."""
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    for name in ("a", "b", "c"):
        write_kinect_csv(corpus / f"{name}.csv", wave_motion(40, seed=ord(name)))
    report = corpus / "r.parquet"
    first = curate(corpus, report, threads)
    assert (first.computed, first.unchanged) == (3, 0)
    (corpus / "b.csv").write_text("garbage\n")
    (corpus / "c.csv").unlink()
    second = curate(corpus, report, threads)
    assert (second.items, second.computed, second.unchanged) == (2, 1, 1)
    rows = {r["path"]: r for r in pq.read_table(report).to_pylist()}
    assert sorted(rows) == ["a.csv", "b.csv"] and rows["b.csv"]["flags"] == ["error"]
    assert second.skipped == []


def test_a_missing_source_file_is_an_error_row_of_that_source_only(tmp_path: Path) -> None:
    for i in range(2):
        write_kinect_csv(tmp_path / f"k{i}.csv", wave_motion(40, seed=1, noise_seed=i))
    create_session(tmp_path / "s", [("k0", tmp_path / "k0.csv"), ("k1", tmp_path / "k1.csv")])
    (tmp_path / "s" / "k1.arrow").unlink()
    result = curate_item(Item("session", tmp_path / "s", "s"), None, None)
    assert result.rows is not None
    k0, k1 = result.rows
    assert k1["flags"] == ["error"] and "'k1.arrow' not found" in k1["error"]
    assert k0.get("error") is None and k0["rows"] == 40 and k0.get("disagreement_m") is None
    assert any(n.startswith("disagreement_m: ") for n in k0["notes"])
