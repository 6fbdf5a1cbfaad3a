"""Issue #17, sessions you can trust: one person stays one body, calibration is never silently
wrong, sync survives dirty clocks, the manifest trusts nothing it cannot check."""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from typer.testing import CliRunner

from kinlog.cli import app
from kinlog.errors import KinlogError
from kinlog.session.association import SensorRows, associate
from kinlog.session.directory import create_session, open_session
from kinlog.session.manifest import MANIFEST_NAME
from kinlog.session.sync import DUPLICATE, OTHER_BODY, SourceFrames, plan_sync
from kinlog.simulate.motion import Motion, builtin_motion
from kinlog.simulate.samples import wave_motion, write_kinect_csv
from kinlog.simulate.writer import simulate_session

runner = CliRunner()
PERIOD_NS = 1e9 / 30


def _travelling(base: str, duration_s: float, seed: int) -> Motion:
    """A built-in motion carried along a wandering path (1.4 m side to side, 1 m back and
    forth) with hops: the subject travels and turns through the sensors' views."""
    motion = builtin_motion(base, duration_s, seed)
    t = motion.times_s
    hop = 0.25 * np.abs(np.sin(2 * np.pi * 0.9 * t)) * (np.sin(2 * np.pi * t / 13) > 0.6)
    path = np.stack([1.4 * np.sin(2 * np.pi * t / 9), hop, np.sin(2 * np.pi * t / 7)], axis=1)
    return Motion(f"travelling_{base}", motion.rate_hz, motion.positions + path[:, None, :])


def _one_body(plan_bodies: dict[str, object]) -> tuple[float, float]:
    """(main body's share, largest other body's share) of every observation."""
    bodies = {int(b): n for b, n in plan_bodies["bodies"].items()}  # type: ignore[attr-defined]
    total = sum(bodies.values())
    main = plan_bodies["main"]
    others = [n for b, n in bodies.items() if b != main]
    return bodies[main] / total, max(others, default=0) / total  # type: ignore[index]


@pytest.mark.parametrize(("base", "seed"), [("walk_circle", 1), ("spin", 2)])
def test_travelling_and_turning_stay_one_body(tmp_path: Path, base: str, seed: int) -> None:
    """Before: walk_circle seed 1 split 2579 / 3954 and fused 1146 of 1801 grid frames."""
    simulate_session(tmp_path / "s", _travelling(base, 40.0, seed), seed=seed)
    session = open_session(tmp_path / "s")
    plan = session.plan()
    main_share, other_share = _one_body(plan.bodies)
    assert main_share >= 0.97 and other_share <= 0.03, plan.bodies
    seen = np.zeros(plan.grid.frames, dtype=bool)  # grid frames where any body is seen
    for body in plan.bodies["bodies"]:  # type: ignore[attr-defined]
        other = session.plan(body=int(body))
        if other.grid.frames == plan.grid.frames:
            seen |= (other.rows >= 0).any(axis=0)
    on_main = (plan.rows >= 0).any(axis=0)
    assert on_main.sum() >= 0.97 * seen.sum(), (on_main.sum(), seen.sum())


def test_sixty_minute_session_stays_one_body_and_is_fast() -> None:
    """An hour of five sensors, built as association rows directly: one walker, each sensor
    losing them about once a minute (a new body id each time), 2 cm noise, one sensor 15 cm
    biased. Before: the subject split at t = 1641 s."""
    rng = np.random.default_rng(0)
    frames = 30 * 3600
    t = np.arange(frames) / 30
    walk = np.stack([1.5 * np.sin(t / 7), 0.9 + 0.05 * np.sin(t), 2 * np.cos(t / 11)], axis=1)
    sensors = []
    for s in range(5):
        lost = np.zeros(frames, dtype=bool)
        for start in rng.integers(0, frames, 60):
            lost[start : start + rng.integers(15, 60)] = True
        keep = np.flatnonzero(~lost)
        ids = np.cumsum(np.r_[0, np.diff(keep) > 1]) + 1000 * s  # new id after each loss
        torso = walk[keep] + rng.normal(0, 0.02, (len(keep), 3)) + (0.15 if s == 4 else 0.0)
        sensors.append(SensorRows(f"k{s}", keep, ids, torso))
    started = time.perf_counter()
    association = associate(sensors, 1 / 30)
    elapsed = time.perf_counter() - started
    main_share, other_share = _one_body(association.to_dict())
    assert main_share >= 0.999 and other_share <= 0.001
    assert elapsed < 10, elapsed  # about 1 s here; the old per-frame loop took minutes


def _csv_session(tmp: Path, frames_a: list[int], frames_b: list[int], n: int = 181,
                 given: bool = True) -> Path:  # fmt: skip
    """Two co-located Kinects (KinectReader CSVs) of one motion, declared calibrated."""
    motion = wave_motion(n, seed=3)
    write_kinect_csv(tmp / "a.csv", motion, frames=frames_a)
    write_kinect_csv(tmp / "b.csv", motion, frames=frames_b)
    calibration = None
    if given:
        calibration = tmp / "cal.toml"
        calibration.write_text(tomli_w.dumps({"b": np.eye(4).tolist()}))
    create_session(tmp / "s", [("a", tmp / "a.csv"), ("b", tmp / "b.csv")],
                   calibration=calibration)  # fmt: skip
    return tmp / "s"


def test_duplicated_rows_drop_nothing_but_themselves(tmp_path: Path) -> None:
    """Before: ten duplicated rows in b shrank the grid from 181 to 106 frames and a lost 74
    of its rows as "other body"."""
    n = 181
    dup = list(range(n))
    for k in range(10, 110, 10):
        dup.insert(dup.index(k), k)
    session = open_session(_csv_session(tmp_path, list(range(n)), dup, n))
    report = session.plan().report()
    assert report["grid"]["frames"] == n
    a, b = report["sources"]["a"], report["sources"]["b"]
    assert a["matched"] == n and a["unmatched"] == {}
    assert b["matched"] == n and b["unmatched"] == {DUPLICATE: 10}


def test_a_same_timestamp_ghost_drops_only_itself() -> None:
    """A second detection at the same timestamp (another body id, elsewhere) is another body:
    the subject's rows all stay."""
    n = 200
    frame = np.arange(n)
    walk = np.stack([np.linspace(0, 2, n), np.ones(n), np.full(n, 2.5)], axis=1)
    ghost_at = np.arange(20, 60)
    rows_a = SensorRows("a", np.r_[frame, ghost_at], np.r_[np.full(n, 7), np.full(40, 8)],
                        np.r_[walk, walk[ghost_at] + [0.0, 0.0, 1.5]])  # fmt: skip
    rows_b = SensorRows("b", frame, np.full(n, 3), walk + 0.01)
    association = associate([rows_a, rows_b], 1 / 30)
    main = association.main
    assert (association.labels[0][:n] == main).all() and (association.labels[1] == main).all()
    assert (association.labels[0][n:] != main).all()
    times = np.r_[frame, ghost_at].astype(np.int64) * int(PERIOD_NS)
    table_ids = np.r_[np.full(n, 7), np.full(40, 8)]
    order = np.argsort(times, kind="stable")
    src = SourceFrames("a", times[order][table_ids[order] == 7], order[table_ids[order] == 7],
                       main, n + 40)  # fmt: skip
    src.unmatched[OTHER_BODY] = 40
    plan = plan_sync([src], 0, 30.0)
    assert plan.grid.frames == n and (plan.rows[0] >= 0).sum() == n


def _frames(times_ns: np.ndarray, name: str = "k") -> SourceFrames:
    return SourceFrames(name, times_ns.astype(np.int64), np.arange(len(times_ns)), 0,
                        len(times_ns))  # fmt: skip


@pytest.mark.parametrize("jump_ns", [10**13, 10**17])
def test_a_timestamp_jump_splits_the_grid_into_segments(jump_ns: int) -> None:
    """Before: 1e17 ns allocated 6 GB and died, 1e13 ns gave a 300,000-frame grid."""
    times = np.r_[np.arange(90), np.arange(90, 180)] * int(PERIOD_NS)
    times[90:] += jump_ns
    plan = plan_sync([_frames(times), _frames(times + 1_000_000, "j")], 0, 30.0)
    assert plan.grid.frames == 180 and len(plan.grid.segments) == 2
    assert (plan.rows >= 0).all()
    assert plan.report()["grid"]["segments"][1] == {
        "start_frame": 90, "frames": 90, "start_ns": int(times[90])}  # fmt: skip
    assert plan.rows.nbytes < 10_000


def test_segments_restart_the_filter_and_keep_counting(tmp_path: Path) -> None:
    """A session whose clocks jump 1e17 ns after 60 frames: two segments, frame indices
    continuous, every grid frame fused, the filter rebuilt at the second segment."""
    session_dir = _csv_session(tmp_path, list(range(120)), list(range(120)), 120)
    for name in ("a", "b"):
        path = tmp_path / f"{name}.csv"
        lines = path.read_text().splitlines()
        for k in range(60, 120):
            ticks, rest = lines[k].split(",", 1)
            lines[k] = f"{int(ticks) + 10**15},{rest}"
        path.write_text("\n".join(lines) + "\n")
    session_dir = tmp_path / "jumped"
    create_session(session_dir, [("a", tmp_path / "a.csv"), ("b", tmp_path / "b.csv")],
                   calibration=tmp_path / "cal.toml")  # fmt: skip
    session = open_session(session_dir)
    plan = session.plan()
    assert plan.grid.frames == 120 and plan.grid.segment_starts() == [0, 60]
    blocks = list(session.run(["default", "smoothed"], plan=plan, chunk=50))
    frames = [k for b in blocks for k in b.frames]
    assert frames == list(range(120))
    results = [r for b in blocks for r in b.results["default"]]
    assert results[60].dt_s < 1.0  # restarted: no 1e8-second prediction across the jump
    assert all(np.isfinite(r.position).all() for r in results)


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda t: t.replace("clock_offset_ns = 0", "clock_offset_ns = 9223372036854775807", 1),
         "out of range"),
        (lambda t: t.replace("clock_offset_ns", "clock_ofset_ns", 1),
         "unknown key 'clock_ofset_ns'; did you mean 'clock_offset_ns'?"),
        (lambda t: t.replace("to_global", "to_globl", 1),
         "unknown key 'to_globl'; did you mean 'to_global'?"),
        (lambda t: t.replace('name = "b"', 'name = "../../x"', 1), "not a safe identifier"),
        (lambda t: t.replace('file = "b.arrow"', 'file = "../b.arrow"', 1),
         "leaves the session folder"),
        (lambda t: t.replace('reference = "a"', 'reference = "a"\nrefrence = "a"', 1),
         "did you mean 'reference'?"),
    ],
)  # fmt: skip
def test_the_manifest_refuses_what_it_cannot_trust(tmp_path: Path, edit, words: str) -> None:
    session_dir = _csv_session(tmp_path, list(range(30)), list(range(30)), 30)
    manifest = session_dir / MANIFEST_NAME
    manifest.write_text(edit(manifest.read_text()))
    result = runner.invoke(app, ["sync", str(session_dir)])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], lines


def test_offsets_near_the_int64_edge_are_one_line(tmp_path: Path) -> None:
    """An offset inside the manifest's bound but with timestamps that would wrap."""
    session_dir = _csv_session(tmp_path, list(range(30)), list(range(30)), 30)
    session = open_session(session_dir)
    spec = session.manifest.source("b")
    session.manifest.with_source(replace(spec, clock_offset_ns=2**60)).save(session_dir)
    # Timestamps are ~3e12 ns here: 2^60 is allowed, just far away: b's rows are a body of
    # their own (no time shared with a's), on a segment of their own.
    session = open_session(session_dir)
    plan = session.plan()
    assert plan.grid.frames == 30 and plan.report()["sources"]["b"]["unmatched"] == {
        OTHER_BODY: 30}  # fmt: skip
    everything = session.plan(body=1)
    assert everything.grid.frames == 30 and everything.grid.anchor_ns > 2**59
    with pytest.raises(KinlogError, match="beyond"):
        from kinlog.session.sync import session_times

        session_times("b", np.array([2**62], dtype=np.int64), 2**60)


def test_unsafe_source_names_and_outside_files(tmp_path: Path) -> None:
    write_kinect_csv(tmp_path / "a.csv", wave_motion(20))
    for bad in ("../x", "/abs", "a/b", ".hidden"):
        with pytest.raises(KinlogError, match="not a safe identifier"):
            create_session(tmp_path / f"s{abs(hash(bad))}", [(bad, tmp_path / "a.csv")])
    assert not (tmp_path / "x.arrow").exists()
    # A source file written as an absolute path outside the session is allowed, and said.
    session_dir = _csv_session(tmp_path, list(range(30)), list(range(30)), 30)
    outside = tmp_path / "elsewhere.arrow"
    os.replace(session_dir / "b.arrow", outside)
    session = open_session(session_dir)
    session.manifest.with_source(replace(session.manifest.source("b"), file=str(outside))).save(
        session_dir
    )
    result = runner.invoke(app, ["inspect", str(session_dir), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["session"]["sources"]["b"]["outside_session"] is True


def test_a_version_1_manifest_opens_and_migrates(tmp_path: Path) -> None:
    session_dir = _csv_session(tmp_path, list(range(30)), list(range(30)), 30)
    path = session_dir / MANIFEST_NAME
    text = path.read_text()
    old = "\n".join(line for line in text.splitlines()
                    if not line.startswith(("manifest_version", "transform_source")))  # fmt: skip
    path.write_text(old + "\n")
    session = open_session(session_dir)
    assert session.manifest.version == 1
    # b's identity was given in the calibration file, but version 1 cannot say so: identity
    # reads as a placeholder, so b is uncalibrated until calibrated or declared.
    assert session.calibration_state() == {"a": "reference", "b": "uncalibrated"}
    session.manifest.save(session_dir)
    assert "manifest_version = 2" in path.read_text()
    assert open_session(session_dir).manifest.version == 2


def test_association_is_cached_and_invalidated(tmp_path: Path) -> None:
    session_dir = _csv_session(tmp_path, list(range(60)), list(range(60)), 60)
    result = runner.invoke(app, ["sync", str(session_dir), "--json"])
    assert result.exit_code == 0, result.output
    assert (session_dir / ".kinlog" / "association.npz").is_file()
    session = open_session(session_dir)
    first = session.association()
    assert session.association_cached
    labels = open_session(session_dir).association().labels
    assert [x.tolist() for x in first.labels] == [x.tolist() for x in labels]
    stat = (session_dir / "b.arrow").stat()
    os.utime(session_dir / "b.arrow", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    again = open_session(session_dir)
    again.association()
    assert not again.association_cached  # a changed source file: recomputed


def test_uncalibrated_paths_say_so(tmp_path: Path) -> None:
    """Identity placeholders, a refused calibration: each leaves the session uncalibrated,
    and fuse says so on stderr in one line; inspect shows the state per sensor."""
    session_dir = _csv_session(tmp_path, list(range(60)), list(range(60)), 60, given=False)
    session = open_session(session_dir)
    assert not session.calibrated and session.uncalibrated == ["b"]
    result = runner.invoke(app, ["fuse", str(session_dir), "-o", str(tmp_path / "f.arrow"),
                                 "--no-diagnostics"])  # fmt: skip
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning")]
    assert len(warnings) == 1 and "b is not calibrated" in warnings[0]
    result = runner.invoke(app, ["inspect", str(session_dir)])
    assert "not calibrated: b" in result.stdout
    spec = session.manifest.source("b")
    refused = replace(spec, transform_source="refused", calibration={"refused": "too few"})
    session.manifest.with_source(refused).save(session_dir)
    assert not open_session(session_dir).calibrated
    given = replace(spec, transform_source="given")
    session.manifest.with_source(given).save(session_dir)
    assert open_session(session_dir).calibrated


def test_calibration_refuses_too_few_inlier_frames_without_aborting(tmp_path: Path) -> None:
    """Sensor b sees the subject (rotated and shifted); sensor c has 6 frames (under
    ``min_frames``, 8). c is refused with its reason, b calibrated, exit 0; then --json keeps
    b's fit unless --force."""
    motion = wave_motion(300, seed=9)
    rot = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    seen = (motion.positions - np.array([1.5, 0.0, 1.0])) @ rot
    write_kinect_csv(tmp_path / "a.csv", motion)
    write_kinect_csv(tmp_path / "b.csv", replace(motion, positions=seen))
    write_kinect_csv(tmp_path / "c.csv", replace(motion, positions=seen), frames=list(range(6)))
    create_session(tmp_path / "s", [(n, tmp_path / f"{n}.csv") for n in "abc"])
    result = runner.invoke(app, ["calibrate", str(tmp_path / "s"), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["sensors"]["b"]["status"] == "calibrated" and "c" in doc["refused"]
    assert "only 6 paired frames" in doc["refused"]["c"] and "need 8" in doc["refused"]["c"]
    session = open_session(tmp_path / "s")
    assert session.calibration_state() == {"a": "reference", "b": "calibrated",
                                           "c": "uncalibrated"}  # fmt: skip
    assert session.manifest.source("c").origin == "refused"
    assert session.floor() is not None  # estimated along with the calibration
    result = runner.invoke(app, ["calibrate", str(tmp_path / "s"), "--json"])
    doc = json.loads(result.stdout)
    assert doc["sensors"]["b"]["status"] == "kept"
    assert doc["sensors"]["b"]["change_from_kept"]["rotation_deg"] < 0.1
    result = runner.invoke(app, ["calibrate", str(tmp_path / "s"), "--json", "--force"])
    assert json.loads(result.stdout)["sensors"]["b"]["status"] == "calibrated"


def test_calibration_exits_1_when_no_sensor_calibrated(tmp_path: Path) -> None:
    motion = wave_motion(60, seed=9)
    write_kinect_csv(tmp_path / "a.csv", motion)
    write_kinect_csv(tmp_path / "b.csv", motion, frames=list(range(8)))
    create_session(tmp_path / "s", [("a", tmp_path / "a.csv"), ("b", tmp_path / "b.csv")])
    result = runner.invoke(app, ["calibrate", str(tmp_path / "s"), "--json"])
    assert result.exit_code == 1
    assert "b" in json.loads(result.stdout)["refused"]


@pytest.mark.parametrize("motion", ["kick", "spin", "walk_circle"])
def test_simulated_calibration_is_accurate_or_refused(tmp_path: Path, motion: str) -> None:
    """--no-calibration sessions: offsets estimated, then calibrate. Facing sensors of a
    standing motion, and of a walk around a circle (whose clock offsets the speed correlation
    gets seconds wrong), land within 3 degrees and 10 cm; a spin in place (every clock alias
    fits) is refused, never accepted wrong. The full sweep: benchmarks/bench_calibration.py."""
    from kinlog.session.calibration import calibrate_sensors, calibration_error
    from kinlog.simulate.rig import Rig

    simulate_session(tmp_path / "s", builtin_motion(motion, 15.0, 0), Rig(sensors=3, arc_deg=90),
                     seed=0, calibrated=False)  # fmt: skip
    session = open_session(tmp_path / "s")
    session.set_offsets({n: e.offset_ns for n, e in session.estimate_offsets().items()})
    outcomes = calibrate_sensors(session)
    errors = calibration_error(session)
    assert errors is not None
    accepted = [n for n, o in outcomes.items() if o.status == "calibrated"]
    for name in accepted:
        assert errors[name]["rotation_deg"] < 10 and errors[name]["translation_m"] < 0.2
    assert all(o.reason for o in outcomes.values() if o.status == "refused")
    if motion in ("kick", "walk_circle"):
        good = [n for n in accepted
                if errors[n]["rotation_deg"] < 3 and errors[n]["translation_m"] < 0.1]  # fmt: skip
        assert len(good) == 2, outcomes


def test_floor_from_the_mocap_frame(tmp_path: Path) -> None:
    """A calibrated simulation: up is the mocap world's y in the reference frame; the floor
    lies at the feet (Kinect foot joints: within a few cm of y = 0)."""
    simulate_session(tmp_path / "s", builtin_motion("kick", 6.0, 0), seed=0)
    session = open_session(tmp_path / "s")
    floor = session.estimate_floor()
    assert floor is not None and floor.source == "mocap"
    mocap = session.manifest.source("mocap").to_global
    true_up = mocap[:3, :3] @ np.array([0.0, 1.0, 0.0])
    assert np.degrees(np.arccos(np.clip(floor.up @ true_up, -1, 1))) < 0.5
    assert abs(floor.height - true_up @ mocap[:3, 3]) < 0.06
    again = open_session(tmp_path / "s").floor()
    assert again is not None and np.allclose(again.up, floor.up, atol=1e-5)
    assert abs(again.height_of(floor.origin)) < 1e-4


def test_coverage_counts_against_the_take(tmp_path: Path) -> None:
    """The reference stops a third of the way through: coverage says ~1/3 of the sources'
    span, not "every grid frame"."""
    n = 150
    session_dir = _csv_session(tmp_path, list(range(n // 3)), list(range(n // 3)), n)
    session = open_session(session_dir)
    coverage = session.coverage()
    assert coverage["span"] == "sources" and coverage["span_frames"] == n // 3
    plan = session.plan()
    wide = plan.coverage((plan.grid.anchor_ns, plan.grid.anchor_ns + int((n - 1) * PERIOD_NS)),
                         "mocap")  # fmt: skip
    assert wide["span_frames"] == n and wide["observed_frames"] == n // 3
