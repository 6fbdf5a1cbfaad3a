"""Sessions and sync: the real dual Azure set, generated rigs with clock trouble, bad manifests."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import tomli_w
from typer.testing import CliRunner

from converters.arrow_file import ArrowReader
from converters.schema import positions_array, tracking_array
from converters.skeletons import AZURE_KINECT, KINECT_V2, SkeletonModel
from kinlog.cli import app
from kinlog.errors import KinlogError
from kinlog.session.directory import create_session, fusion_model, open_session
from kinlog.session.sync import COLLISION, DUPLICATE
from kinlog.simulate.samples import wave_motion, write_azure_csv, write_kinect_csv

runner = CliRunner()
PERIOD_NS = 1e9 / 30


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 rigid transform taking points ``src`` onto ``dst`` (least squares, no scale)."""
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1, 1, d]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, cd - rot @ cs
    return out


@pytest.fixture(scope="module")
def azure_session(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real dual Azure set as a session, the sub's extrinsics solved in this test."""
    folder = shared_data / "azure-dual"
    tmp = tmp_path_factory.mktemp("azure")
    kinects = [("master", folder / "set01_master_positions_3d.csv"),
               ("sub", folder / "set01_sub_positions_3d.csv")]  # fmt: skip
    raw = create_session(tmp / "raw", kinects)
    plan = raw.plan()
    both = (plan.rows[0] >= 0) & (plan.rows[1] >= 0)
    tables = [raw.source(n)[1] for n in ("master", "sub")]
    pos = [positions_array(t.take(plan.rows[i, both]))[:, :27] for i, t in enumerate(tables)]
    track = [tracking_array(t.take(plan.rows[i, both]))[:, :27] == 2 for i, t in enumerate(tables)]
    ok = track[0] & track[1]
    to_master = kabsch(pos[1][ok].astype(float), pos[0][ok].astype(float))
    calibration = tmp / "extrinsics.toml"
    calibration.write_text(tomli_w.dumps({"sub": {"matrix": to_master.tolist()}}))
    result = runner.invoke(app, ["session", "create", str(tmp / "session"),
                                 "--kinect", f"master={kinects[0][1]}",
                                 "--kinect", f"sub={kinects[1][1]}",
                                 "--calibration", str(calibration)])  # fmt: skip
    assert result.exit_code == 0, result.output
    return tmp / "session"


def test_real_dual_azure_sync_pairs_frames_about_1ms_apart(
    azure_session: Path, shared_data: Path
) -> None:
    result = runner.invoke(app, ["sync", str(azure_session), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    pair = report["pairs"]["master/sub"]
    # The sub device's frames land ~1 ms after the master's (data README).
    assert 0.8 < pair["median_ms"] < 1.2
    csv = shared_data / "azure-dual" / "set01_master_positions_3d.csv"
    master_rows = len(csv.read_text().splitlines()) - 1
    assert pair["matched"] == master_rows  # every master frame has its sub partner
    assert report["unmatched"] == {"master": 0, "sub": 0}
    assert report["grid"]["rate_hz"] == pytest.approx(30.0)


def test_real_dual_azure_fuse(azure_session: Path) -> None:
    out = azure_session / "fused.arrow"
    result = runner.invoke(app, ["fuse", str(azure_session), "-o", str(out), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    with ArrowReader(out) as reader:
        fused = reader.read_all()
        assert reader.meta.skeleton is AZURE_KINECT
    assert fused.num_rows == doc["frames"] == doc["sync"]["grid"]["frames"]
    diagnostics = pq.read_table(doc["diagnostics"])
    assert diagnostics.num_rows == fused.num_rows
    assert np.array(diagnostics["noise"][0].as_py()).shape == (2, 32)
    # With the solved extrinsics the fused pelvis stays within a few cm of the master's.
    session = open_session(azure_session)
    plan = session.plan()
    master = session.source("master")[1]
    rows = plan.rows[0]
    seen = rows >= 0
    master_pelvis = positions_array(master.take(rows[seen]))[:, 0]
    fused_pelvis = positions_array(fused)[seen, 0]
    assert np.median(np.linalg.norm(fused_pelvis - master_pelvis, axis=1)) < 0.05


def _rig(tmp: Path, offsets_ns: list[int], frames: list[list[int]], n: int = 1800) -> Path:
    """Azure-CSV sensors seeing one motion, each with its clock offset and frame list."""
    inputs = []
    for i, (offset, order) in enumerate(zip(offsets_ns, frames, strict=True)):
        path = tmp / f"k{i}.csv"
        motion = wave_motion(n, seed=7, noise_seed=i)
        write_azure_csv(path, motion, start_us=5_000_000 + offset // 1000, frames=order)
        inputs.append(f"k{i}={path}")
    args = ["session", "create", str(tmp / "session")]
    for value in inputs:
        args += ["--kinect", value]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return tmp / "session"


def _troubled_frames(n: int, rng: np.random.Generator, stop: int | None = None) -> list[int]:
    """1 % dropped, 10 duplicated, one block of 15 reversed, optionally stopping at ``stop``."""
    frames = [k for k in range(n if stop is None else stop) if rng.random() >= 0.01]
    for k in rng.choice(len(frames), 10, replace=False):
        frames.insert(int(k), frames[int(k)])
    start = len(frames) // 3
    frames[start : start + 15] = frames[start : start + 15][::-1]
    return frames


def test_generated_rig_offsets_drops_duplicates_order_and_a_dead_reference(tmp_path: Path):
    rng = np.random.default_rng(11)
    n = 1800
    # k0, the reference, stops halfway; k1 is 2.35 s ahead, k2 7 s behind.
    offsets = [0, 2_345_678_000, -7_000_000_000]
    frames = [_troubled_frames(n, rng, stop=n // 2), _troubled_frames(n, rng),
              _troubled_frames(n, rng)]  # fmt: skip
    session_dir = _rig(tmp_path, offsets, frames, n)
    result = runner.invoke(app, ["sync", str(session_dir), "--estimate-offsets", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    for i in (1, 2):
        # Device clock reads `offset` ahead, so the offset to add is its negative.
        error_ns = report["offsets"][f"k{i}"]["offset_ms"] * 1e6 + offsets[i]
        assert abs(error_ns) < PERIOD_NS, (i, error_ns)
    # Every input row accounted for: on the grid, or unmatched with a reason.
    for i, src in enumerate(report["sources"].values()):
        assert src["rows"] == len(frames[i])
        assert src["matched"] + sum(src["unmatched"].values()) == src["rows"]
        assert src["unmatched"].get(DUPLICATE) == 10
        assert src["out_of_order"] >= 1
        assert set(src["unmatched"]) <= {DUPLICATE, COLLISION}
    # With offsets applied the sensors pair frame for frame, well within a frame.
    for pair in report["pairs"].values():
        assert abs(pair["median_ms"]) < 1.0 and pair["matched"] > n // 3
    # Uncalibrated, k1 and k2 are left out of fusion (and the session says so) ...
    session = open_session(session_dir)
    assert session.calibration_state() == {"k0": "reference", "k1": "uncalibrated",
                                           "k2": "uncalibrated"}  # fmt: skip
    assert not session.calibrated and "k1, k2 are not calibrated" in session.readiness_warning()
    late = list(session.fuse())[int(0.8 * session.plan().grid.frames)][1]
    assert not np.isfinite(late.d2).any()  # the reference is dead there: nothing fused
    # ... here they truly share the reference's frame: declared so, they fuse.
    manifest = session.manifest
    for name in ("k1", "k2"):
        manifest = manifest.with_source(replace(manifest.source(name), transform_source="given"))
    manifest.save(session_dir)
    # The grid runs on after the reference stops: groups there hold the other two sensors.
    session = open_session(session_dir)
    assert session.calibrated and session.readiness_warning() is None
    plan = session.plan()
    assert plan.grid.frames >= n - 2
    groups = list(session.frames(plan))
    late = groups[int(0.8 * len(groups))]
    assert not late.valid[0].any() and late.valid[1].any() and late.valid[2].any()
    fused = list(session.fuse("default", plan=plan))
    assert np.isfinite(fused[-1][1].position).all()


def test_sync_groups_are_in_the_global_frame(tmp_path: Path) -> None:
    """A sensor rotated 90 degrees about y and shifted 1 m sees the same body at the same
    global positions once its to_global is applied."""
    motion = wave_motion(30, seed=1, noise_seed=0)
    rot = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    shift = np.array([1.0, 0.0, 0.5])
    seen = motion.positions.copy()
    seen[:, 0] = (motion.positions[:, 0] - shift) @ rot  # the second sensor's own frame
    write_kinect_csv(tmp_path / "a.csv", motion)
    write_kinect_csv(tmp_path / "b.csv", type(motion)(seen, motion.tracking_state, motion.present))
    to_global = np.eye(4)
    to_global[:3, :3], to_global[:3, 3] = rot, shift
    calibration = tmp_path / "cal.json"
    calibration.write_text(json.dumps({"b": {"rotation": rot.tolist(),
                                             "translation": shift.tolist()}}))  # fmt: skip
    session = create_session(tmp_path / "s", [("a", tmp_path / "a.csv"), ("b", tmp_path / "b.csv")],
                             calibration=calibration)  # fmt: skip
    groups = list(session.frames(chunk=7))
    assert len(groups) == 30
    for k in (0, 13, 29):
        np.testing.assert_allclose(groups[k].positions[1], groups[k].positions[0], atol=2e-5)
        # The CSV holds 6 significant digits: 5e-6 m at 2.5 m.
        np.testing.assert_allclose(groups[k].positions[0], motion.positions[k, 0], atol=1e-5)


def test_mixed_rig_fuses_in_kinect_v2_through_the_map(tmp_path: Path) -> None:
    motion = wave_motion(20, seed=2)
    write_kinect_csv(tmp_path / "v2.csv", motion, start_ticks=22_002_000)  # = the Azure clock
    write_azure_csv(tmp_path / "az.csv", motion)  # Azure axes: x and y negated
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    (tmp_path / "cal.toml").write_text(tomli_w.dumps({"az": {"matrix": flip.tolist()}}))
    session = create_session(tmp_path / "s", [("v2", tmp_path / "v2.csv"),
                                              ("az", tmp_path / "az.csv")],
                             calibration=tmp_path / "cal.toml")  # fmt: skip
    assert session.skeleton is KINECT_V2
    group = next(iter(session.frames()))
    knee = KINECT_V2.index("KneeLeft")
    np.testing.assert_allclose(group.positions[1, knee], group.positions[0, knee], atol=1e-5)
    with pytest.raises(KinlogError, match="cannot fuse skeleton models azure_kinect and marker"):
        fusion_model([AZURE_KINECT, SkeletonModel("marker", ("a",), ())])


@pytest.fixture
def small_session(tmp_path: Path) -> Path:
    write_kinect_csv(tmp_path / "a.csv", wave_motion(10))
    create_session(tmp_path / "s", [("a", tmp_path / "a.csv")])
    return tmp_path / "s"


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda t: t.replace('reference = "a"', 'reference = "zz"'), "field 'reference' is 'zz'"),
        (lambda t: t.replace('role = "kinect"', 'role = "camera"'), "sources[0]: field 'role'"),
        (lambda t: t.replace('name = "s"\n', ""), "missing field 'name'"),
        (lambda t: t.replace("clock_offset_ns = 0", 'clock_offset_ns = "x"'),
         "field 'clock_offset_ns' must be int"),
        (lambda t: t.replace("1.0,", "2.0,", 1), "to_global: not a rigid transform"),
        (lambda t: t.replace('file = "a.arrow"', 'file = "gone.arrow"'), "'gone.arrow' not found"),
        (lambda t: t.replace('skeleton = "kinect_v2"', 'skeleton = "azure_kinect"'),
         "the manifest says 'azure_kinect'"),
        (lambda t: t + "[[", "not valid TOML"),
    ],
)  # fmt: skip
def test_bad_manifest_is_one_line(small_session: Path, edit, words: str) -> None:
    manifest = small_session / "session.toml"
    manifest.write_text(edit(manifest.read_text()))
    result = runner.invoke(app, ["sync", str(small_session)])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], lines


def test_create_is_all_or_nothing(tmp_path: Path) -> None:
    write_kinect_csv(tmp_path / "a.csv", wave_motion(10))
    (tmp_path / "b.csv").write_text("garbage,1,2\n")
    result = runner.invoke(app, ["session", "create", str(tmp_path / "s"),
                                 "--kinect", f"a={tmp_path / 'a.csv'}",
                                 "--kinect", f"b={tmp_path / 'b.csv'}"])  # fmt: skip
    assert result.exit_code == 1 and "b.csv" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv", "b.csv"]
    result = runner.invoke(app, ["session", "create", str(tmp_path / "s"), "--kinect", "a.csv"])
    assert result.exit_code == 1 and "NAME=FILE" in result.stderr


def test_fuse_writes_what_the_api_computes(small_session: Path, tmp_path: Path) -> None:
    """The fused Arrow and the diagnostics equal session.fuse() frame by frame, with a config
    file changing the result (a huge r0 against the default)."""
    from fusion import FusionConfig
    from kinlog.config import load_config, save_config

    config = FusionConfig(r0=0.5, theta_f=0.1)
    save_config(config, tmp_path / "fusion.toml")
    assert load_config(tmp_path / "fusion.toml") == config
    out = tmp_path / "fused.arrow"
    result = runner.invoke(app, ["fuse", str(small_session), "-o", str(out), "--method",
                                 "paper", "--config", str(tmp_path / "fusion.toml")])  # fmt: skip
    assert result.exit_code == 0, result.output
    expected = [r for _, r in open_session(small_session).fuse("paper", config)]
    with ArrowReader(out) as reader:
        fused = reader.read_all()
    np.testing.assert_allclose(positions_array(fused), [r.position for r in expected],
                               rtol=1e-6)  # fmt: skip
    diagnostics = pq.read_table(out.with_name("fused.diagnostics.parquet"))
    np.testing.assert_array_equal(np.array(diagnostics["likelihood_noise"].to_pylist()),
                                  [r.likelihood_noise for r in expected])  # fmt: skip
    default = [r for _, r in open_session(small_session).fuse("paper")]
    assert not np.allclose(default[-1].position, expected[-1].position)
    bad = tmp_path / "bad.toml"
    bad.write_text("[fusion]\nr_zero = 1.0\n")
    result = runner.invoke(app, ["fuse", str(small_session), "-o", str(out), "--config", str(bad)])
    assert result.exit_code == 1 and "unknown fusion config key(s): r_zero" in result.stderr


def test_sensors_at_other_rates(tmp_path: Path) -> None:
    """A 60 Hz sensor gives the 30 Hz grid every other frame (the rest are collisions); a
    15 Hz sensor fills every other grid frame."""
    ref, fast, slow = wave_motion(60), wave_motion(119, rate_hz=60), wave_motion(30, rate_hz=15)
    for name, motion in (("ref", ref), ("fast", fast), ("slow", slow)):
        write_kinect_csv(tmp_path / f"{name}.csv", motion, start_ticks=10_000_000)
    session = create_session(tmp_path / "s", [(n, tmp_path / f"{n}.csv")
                                              for n in ("ref", "fast", "slow")])  # fmt: skip
    report = session.plan().report()
    assert report["grid"]["frames"] == 60 and report["grid"]["rate_hz"] == pytest.approx(30)
    fast_src, slow_src = report["sources"]["fast"], report["sources"]["slow"]
    assert fast_src["matched"] == 60 and fast_src["unmatched"] == {COLLISION: 59}
    assert slow_src["matched"] == 30 and slow_src["unmatched"] == {}
    plan = session.plan()
    assert (plan.rows[2, ::2] >= 0).all() and (plan.rows[2, 1::2] < 0).all()
    assert report["pairs"]["ref/fast"]["max_ms"] == pytest.approx(0, abs=0.01)


def test_inspect_session_json(small_session: Path) -> None:
    result = runner.invoke(app, ["inspect", str(small_session), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["session"]["reference"] == "a" and doc["session"]["skeleton"] == "kinect_v2"
    assert doc["session"]["sources"]["a"]["to_global"] == np.eye(4).tolist()
    assert [s["name"] for s in doc["sources"]] == ["a"] and doc["sources"][0]["rows"] == 10


def test_fuse_smooth_writes_the_smoothed_track(small_session: Path, tmp_path: Path) -> None:
    out = tmp_path / "smooth.arrow"
    args = ["fuse", str(small_session), "-o", str(out), "--method", "smoothed"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    smoothed = [r.position for _, r in open_session(small_session).fuse("smoothed")]
    forward = [r.position for _, r in open_session(small_session).fuse("default")]
    with ArrowReader(out) as reader:
        written = positions_array(reader.read_all())
    np.testing.assert_allclose(written, smoothed, rtol=1e-6)
    # The last frame has no future: smoothing leaves it; earlier frames move.
    np.testing.assert_allclose(smoothed[-1], forward[-1], atol=1e-12)
    assert not np.allclose(smoothed[0], forward[0])
