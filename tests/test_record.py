"""The .rrd read back with rerun's RrdReader equals the fusion results, frame by frame, and
holds what a researcher reads off it: trust (weights), capped noise with flags, errors per
method, the truth on both timelines, labels off, one recording per run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from rrd_helpers import read_rrd, read_static, recording_ids, stacked
from typer.testing import CliRunner

from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.evaluate.truth import mocap_truth
from kinlog.record.blueprint import Scene, blueprint
from kinlog.record.recorder import NOISE_SD_CAP_CM, RecordOptions, record_session
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import wave_motion, write_kinect_csv

runner = CliRunner()
N_FRAMES = 90
SENSORS = ["k0", "k1", "k2"]
JUMP = slice(60, 66)  # k1 jumps 40 cm away here: its likelihood collapses, noise is capped


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three sensors seeing one motion (the third drops a stretch, the second jumps away for
    a few frames), identity extrinsics."""
    tmp = tmp_path_factory.mktemp("rec")
    inputs = []
    for i in range(3):
        frames = [k for k in range(N_FRAMES) if i != 2 or not 30 <= k < 45]
        motion = wave_motion(N_FRAMES, seed=4, noise_seed=i)
        if i == 1:
            motion.positions[JUMP] += np.array([0.4, 0.0, 0.0])
        write_kinect_csv(tmp / f"k{i}.csv", motion, frames=frames)
        inputs.append((f"k{i}", tmp / f"k{i}.csv"))
    create_session(tmp / "session", inputs, calibration=identity_extrinsics(tmp, 3))
    return tmp / "session"


def identity_extrinsics(folder: Path, n: int) -> Path:
    """Known extrinsics for sensors k0..k<n-1> that share one frame: the identity, given (an
    identity nobody gave is a placeholder, and its sensor is left out of fusion)."""
    path = folder / "extrinsics.toml"
    eye = "[[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]"
    path.write_text("".join(f"k{i} = {eye}\n" for i in range(n)))
    return path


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


@pytest.fixture(scope="module")
def recorded(session_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    """The fixture session recorded with default (primary) and average, against the
    stand-in truth; the .rrd read back, and default's results by fusing again."""
    out = tmp_path_factory.mktemp("rrd") / "s.rrd"
    summary = record_session(open_session(session_dir), out,
                             RecordOptions(methods=("default", "average")),
                             truth_of(session_dir))  # fmt: skip
    expected = [r for _, r in open_session(session_dir).fuse("default")]
    return out, summary, read_rrd(out), expected


def test_rrd_holds_every_intermediate_frame_by_frame(session_dir: Path, recorded) -> None:
    out, summary, (columns, static, blueprints), expected = recorded
    assert summary.frames == N_FRAMES and out.stat().st_size == summary.bytes
    average = [r for _, r in open_session(session_dir).fuse("average")]
    groups = list(open_session(session_dir).frames())
    assert blueprints == 1
    for quantity, scale in (("d2", 1.0), ("vote", 1.0), ("theta", 100.0)):
        for s, sensor in enumerate(SENSORS):
            entity = columns[f"/fusion/{quantity}/{sensor}"]
            assert entity["frame"] == list(range(N_FRAMES))
            logged = np.array(entity["Scalars:scalars"], dtype=float)
            want = scale * np.array([getattr(r, quantity)[s] for r in expected], dtype=float)
            np.testing.assert_allclose(logged, want, rtol=1e-12)
    # derivable from d2, no longer logged
    assert not [e for e in columns if "likelihood" in e]
    swapped = np.array(columns["/fusion/swapped/k1"]["Scalars:scalars"], dtype=float)
    np.testing.assert_array_equal(swapped[:, 0], [r.swapped[1] for r in expected])
    tracking = np.array(columns["/fusion/tracking_state/k2"]["Scalars:scalars"])
    np.testing.assert_array_equal(tracking, [g.tracking_state[2] for g in groups])
    fast = np.array(columns["/fusion/fast"]["Scalars:scalars"])
    np.testing.assert_array_equal(fast, [r.fast for r in expected])
    innovation = np.array(columns["/fusion/innovation"]["Scalars:scalars"], dtype=float)
    np.testing.assert_allclose(innovation, [100 * np.linalg.norm(r.innovation, axis=1)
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
    # Static setup: coordinates and annotation context, camera poses, series styles.
    assert {"/world", "/world/k0/camera", "/fusion/d2/k0", "/error/default/mean"} <= static
    for entity in ("/fusion/d2/k0", "/world/fused/skeleton", "/error/average/mean"):
        assert {"frame", "time"} <= set(columns[entity])
    time_ns = np.array(columns["/fusion/d2/k0"]["time"])
    assert time_ns[0] == 0 and np.allclose(np.diff(time_ns), 1e9 / 30, atol=1)


def test_weights_sum_to_one_and_follow_the_fused_noise(recorded) -> None:
    """fusion/weight/<sensor>: per fused joint and frame the sensors' shares sum to 1, and
    each is the fused variance over the observation's (what inverse-variance fusion gives
    it), so a sensor the filter distrusts gets next to nothing, not a constant 1/N."""
    _, _, (columns, _, _), expected = recorded
    weights = stacked(columns, [f"/fusion/weight/{s}" for s in SENSORS])  # (n, S, J)
    noise = np.array([r.noise for r in expected], dtype=float)
    fused_noise = np.array([r.fused_noise for r in expected], dtype=float)
    observed = np.isfinite(noise)
    assert np.array_equal(np.isfinite(weights), observed)  # NaN exactly where not observed
    fused = observed.any(axis=1)
    np.testing.assert_allclose(np.nansum(weights, axis=1)[fused], 1.0, atol=1e-9)
    share = fused_noise[:, None, :] / noise
    np.testing.assert_allclose(weights[observed], share[observed], rtol=1e-6)
    assert np.nanstd(weights) > 0.05  # not a constant third
    # k1 jumped away in JUMP: it carries almost none of its joints' weight there
    assert np.nanmedian(weights[JUMP, 1]) < 0.01 and np.nanmean(weights[:30, 1]) > 0.2
    # In 3D each sensor's joints are sized by that weight: bigger weight, bigger point.
    radii = columns["/world/k1/skeleton"]["Points3D:radii"]
    ids = columns["/world/k1/skeleton"]["Points3D:keypoint_ids"]
    jumped = np.mean([np.mean(radii[k]) for k in range(JUMP.start, JUMP.stop)])
    before = np.mean([np.mean(radii[k]) for k in range(10, 30)])
    assert jumped < 0.5 * before
    k = 20
    order = np.argsort(weights[k, 1, ids[k]])
    assert np.all(np.diff(np.array(radii[k])[order]) >= -1e-7)  # monotonic in the weight


def test_noise_is_a_capped_sd_in_cm_and_every_capped_value_is_flagged(recorded) -> None:
    _, _, (columns, _, _), expected = recorded
    raw_sd = 100 * np.sqrt(np.array([r.noise for r in expected], dtype=float))  # (n, S, J)
    logged = stacked(columns, [f"/fusion/noise/{s}" for s in SENSORS])
    assert np.nanmax(logged) <= NOISE_SD_CAP_CM
    over = raw_sd > NOISE_SD_CAP_CM
    assert over[JUMP, 1].any(), "the jump should push k1's noise over the cap"
    np.testing.assert_array_equal(logged[over], NOISE_SD_CAP_CM)
    below = np.isfinite(raw_sd) & ~over
    np.testing.assert_allclose(logged[below], raw_sd[below], rtol=1e-12)
    for s, sensor in enumerate(SENSORS):
        flags = columns.get(f"/fusion/capped/{sensor}", {"frame": [], "Scalars:scalars": []})
        flagged = np.zeros((N_FRAMES, 25), bool)
        for frame, row in zip(flags["frame"], flags["Scalars:scalars"], strict=True):
            flagged[frame] = [v == 1.0 for v in row]
        np.testing.assert_array_equal(flagged, over[:, s])
    share = np.array(columns["/fusion/capped_share"]["Scalars:scalars"], dtype=float)
    with np.errstate(invalid="ignore"):
        want = over.sum(axis=2) / np.isfinite(raw_sd).sum(axis=2)
    np.testing.assert_allclose(share, want, equal_nan=True)


def test_error_mean_is_the_mean_of_the_16_joints(session_dir: Path, recorded) -> None:
    _, _, (columns, _, _), expected = recorded
    groups = list(open_session(session_dir).frames())
    truth = truth_of(session_dir)(np.array([g.t_ns for g in groups]))
    by_hand = 100 * np.sqrt(((np.array([r.position for r in expected]) - truth) ** 2).sum(-1))
    joints = np.array(columns["/error/default/joints"]["Scalars:scalars"], dtype=float)
    np.testing.assert_allclose(joints, by_hand, rtol=1e-9)
    mean = np.array(columns["/error/default/mean"]["Scalars:scalars"], dtype=float)
    assert mean.shape == (N_FRAMES, 1) and len(KINECT_V2.evaluation) == 16
    np.testing.assert_allclose(mean[:, 0], by_hand[:, list(KINECT_V2.evaluation)].mean(1))
    average = np.array(columns["/error/average/joints"]["Scalars:scalars"], dtype=float)
    average_mean = np.array(columns["/error/average/mean"]["Scalars:scalars"], dtype=float)
    np.testing.assert_allclose(average_mean[:, 0], average[:, list(KINECT_V2.evaluation)].mean(1))


def test_series_are_named_by_whose_value_and_labels_are_off(recorded) -> None:
    out, _, _, _ = recorded
    static = read_static(out)
    for entity in ("/world/k0/skeleton", "/world/k2/skeleton", "/world/fused/skeleton",
                   "/world/methods/average/skeleton", "/world/truth/skeleton"):  # fmt: skip
        assert static[entity]["Points3D:show_labels"] == [False], entity
    names = static["/fusion/weight/k1"]["SeriesLines:names"]
    assert names[17] == "k1 KneeRight weight" and len(names) == 25
    colors = set(static["/fusion/weight/k1"]["SeriesLines:colors"])
    assert len(colors) == 1  # one colour per sensor, in every per-sensor series
    focus = static["/focus/KneeRight/weight"]["SeriesLines:names"]
    assert focus == [f"{s} KneeRight weight" for s in SENSORS]
    assert static["/focus/KneeRight/weight"]["SeriesLines:colors"][1] in colors
    assert static["/error/default/mean"]["SeriesLines:names"] == [
        "default: mean error, 16 joints (cm)"
    ]
    visible = static["/error/default/joints"]["SeriesLines:visible_series"]
    assert visible.count(True) == 1 and visible[17]  # per joint hidden but the focus joint
    assert "SeriesPoints:markers" in static["/fusion/vote/k0"]  # discrete: points, not lines


def test_the_overview_puts_3d_error_and_trust_on_one_screen() -> None:
    scene = Scene(sensors=["a", "b"], methods=["default", "centre"], focus="KneeLeft",
                  has_truth=True, diagnostics=True, floor_up=np.array([0.0, 1.0, 0.0]),
                  floor_origin=np.array([0.0, -1.2, 2.0]))  # fmt: skip
    tabs = blueprint(scene, NOISE_SD_CAP_CM).root_container
    overview = tabs.contents[0]
    assert overview.name == "overview" and tabs.active_tab == 0
    spatial, plots = overview.contents
    assert isinstance(spatial, rrb.Spatial3DView)
    titles = [str(v.name) for v in plots.contents]
    assert "mean error" in titles[0] and "(cm" in titles[0]
    assert "trust in KneeLeft" in titles[1]
    assert all("(" in t for t in titles)  # every view names its unit


def test_two_records_of_one_session_are_two_recordings(session_dir: Path, tmp_path: Path) -> None:
    first = record_session(open_session(session_dir), tmp_path / "a.rrd", RecordOptions())
    second = record_session(open_session(session_dir), tmp_path / "b.rrd", RecordOptions())
    ids = recording_ids(tmp_path / "a.rrd") + recording_ids(tmp_path / "b.rrd")
    assert len(ids) == 2 and ids[0] != ids[1]
    assert ids == [first.recording_id, second.recording_id]
    name = read_static(tmp_path / "a.rrd")["/__properties"]["RecordingInfo:name"][0]
    assert name.startswith("session · default · ") and name == first.recording_name


def test_the_sinks_take_each_chunk_of_frames_before_the_next_is_sent(
    session_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At most one chunk of frames waits for the file writer: the recorder waits for the
    sinks (a flush) before each send, so the SDK's queue cannot pile up a long session."""
    import rerun as rr

    import kinlog.record.recorder as recorder

    calls: list[str] = []
    for name in ("flush", "send_chunks"):
        original = getattr(rr.RecordingStream, name)

        def spy(self: rr.RecordingStream, *args: object, _f=original, _n=name, **kw: object):
            calls.append(_n)
            return _f(self, *args, **kw)

        monkeypatch.setattr(rr.RecordingStream, name, spy)
    monkeypatch.setattr(recorder, "CHUNK_FRAMES", 16)  # 90 frames: six chunks of frames
    record_session(open_session(session_dir), tmp_path / "q.rrd", RecordOptions())
    sends = [i for i, call in enumerate(calls) if call == "send_chunks"]
    assert len(sends) >= 6
    assert all(calls[i - 1] == "flush" for i in sends)
    assert calls[-1] == "flush"  # and everything was delivered before the file was closed
    assert len(read_rrd(tmp_path / "q.rrd")[0]["/world/fused/skeleton"]["frame"]) == N_FRAMES


def test_a_set_up_that_fails_stops_the_fusing_thread(
    session_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The pipeline starts before the set-up (its next block fused meanwhile); a set-up that
    raises leaves no background thread behind and no file, even while the error is held."""
    import threading

    import kinlog.record.recorder as recorder

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("blueprint broke")

    from kinlog.session.directory import Session

    run = Session.run  # blocks of 16 frames: the thread has more to fuse than one block
    monkeypatch.setattr(Session, "run", lambda self, m, c=None, p=None: run(self, m, c, p, 16))
    monkeypatch.setattr(recorder, "blueprint", broken)
    with pytest.raises(RuntimeError, match="blueprint broke") as failure:
        record_session(open_session(session_dir), tmp_path / "x.rrd", RecordOptions())
    # the traceback (a notebook keeps the last one) holds record_session's frame and with it
    # the pipeline: the thread is stopped anyway
    assert failure.tb is not None
    assert not [t for t in threading.enumerate() if t.name == "kinlog-ahead"]
    assert not list(tmp_path.iterdir())


def test_record_cli_options(session_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "d.rrd"
    args = ["record", str(session_dir), "-o", str(out), "--decimate", "3", "--no-diagnostics",
            "--methods", "centre,average", "--json"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    columns, _, _ = read_rrd(out)
    assert not [e for e in columns if e.startswith(("/fusion", "/focus"))]
    assert columns["/world/fused/skeleton"]["frame"] == list(range(0, N_FRAMES, 3))
    assert "/world/methods/centre/skeleton" in columns
    result = runner.invoke(app, ["record", str(session_dir), "-o", str(out), "--methods", "nope"])
    assert result.exit_code == 1 and "unknown method 'nope'" in result.stderr
    result = runner.invoke(app, ["record", str(session_dir), "-o", str(out),
                                 "--focus-joint", "Tail"])  # fmt: skip
    assert result.exit_code == 1 and result.stderr.count("\n") == 1
    assert "no joint 'Tail'" in result.stderr
    result = runner.invoke(app, ["record", str(session_dir), "-o", str(out),
                                 "--focus-joint", "ElbowLeft"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "/focus/ElbowLeft/weight" in read_rrd(out)[0]


def mocap_session(folder: Path) -> Path:
    """Two Kinects that see the mocap's motion shifted 2 cm along x, and the mocap."""
    truth = wave_motion(N_FRAMES, seed=4, noise_seed=0)
    shifted = truth.positions + np.array([0.02, 0.0, 0.0])
    for i in range(2):
        write_kinect_csv(
            folder / f"k{i}.csv",
            type(truth)(shifted, np.full_like(truth.tracking_state, 2), truth.present),
        )
    write_kinect_csv(folder / "mocap.csv", truth)
    create_session(
        folder / "s",
        [(f"k{i}", folder / f"k{i}.csv") for i in range(2)],
        mocap=[("mocap", folder / "mocap.csv")],
        calibration=identity_extrinsics(folder, 2),
    )
    return folder / "s"


def test_record_logs_error_and_truth_against_the_session_mocap(tmp_path: Path) -> None:
    """A session with a mocap source gets error/<method> for default, centre and average
    (the default comparison): the sensors see the truth plus a known constant 2 cm offset
    along x, so every joint's error is 2 cm; the truth is on both timelines."""
    mocap_session(tmp_path)
    out = tmp_path / "m.rrd"
    result = runner.invoke(app, ["record", str(tmp_path / "s"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    columns, _, _ = read_rrd(out)
    assert {e for e in columns if e.endswith("/mean")} == {
        f"/error/{m}/mean" for m in ("default", "centre", "average")
    }
    error = np.array(columns["/error/average/joints"]["Scalars:scalars"], dtype=float)
    # The CSV clock ticks at 333333 x 100 ns, the grid at 1/30 s: by the last frame the grid
    # is 3 us past the last mocap sample, outside its span, so that frame has no truth.
    assert np.isnan(error[-1]).all() and np.isfinite(error[:-1]).all()
    np.testing.assert_allclose(error[:-1], 2.0, atol=1e-3)  # cm: mean of two shifted views
    # The mocap at its own rate on `time` only; the truth on the grid on both timelines,
    # equal to what evaluate scores against.
    assert "/world/mocap/skeleton" in columns and "frame" not in columns["/world/mocap/skeleton"]
    grid = columns["/world/truth/skeleton"]
    assert {"frame", "time"} <= set(grid) and grid["frame"] == list(range(N_FRAMES))
    session = open_session(tmp_path / "s")
    t_ns = np.array([g.t_ns for g in session.frames()])
    want = mocap_truth(session)(t_ns)
    np.testing.assert_allclose(grid["Points3D:positions"][5], want[5], rtol=1e-6)
    assert len(grid["Points3D:positions"][-1]) == 0  # no truth there: no points


def test_the_mocap_goes_out_with_the_chunks_of_frames_every_row_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each chunk of frames sends its share of the mocap rows (whole pieces), the rest after
    the stream: every mocap row is logged once, in the file's order, and the first pieces
    went out before the last frames (a live viewer sees the mocap as the frames arrive)."""
    import kinlog.record.recorder as recorder

    session_dir = mocap_session(tmp_path)
    sent: list[str] = []
    add = recorder.ChunkBatch.add

    def spy(self: recorder.ChunkBatch, path: str, *args: object) -> None:
        sent.append(path)
        add(self, path, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(recorder.ChunkBatch, "add", spy)
    monkeypatch.setattr(recorder, "CHUNK_FRAMES", 16)
    monkeypatch.setattr(recorder, "MOCAP_CHUNK_ROWS", 10)
    out = tmp_path / "i.rrd"
    session = open_session(session_dir)
    record_session(session, out, RecordOptions(), truth=mocap_truth(session))
    mocap = [i for i, path in enumerate(sent) if path == "world/mocap/skeleton"]
    fused = [i for i, path in enumerate(sent) if path == "world/fused/skeleton"]
    assert len(mocap) == 9 and len(fused) == 6  # 90 rows in pieces of 10; 90 frames by 16
    assert mocap[0] < fused[-1]
    table = session.source("mocap")[1]
    logged = read_rrd(out)[0]["/world/mocap/skeleton"]
    times = np.asarray(logged["time"], dtype="timedelta64[ns]").astype(np.int64)
    t_ns = table.column("timestamp_ns").to_numpy() - session.plan().grid.anchor_ns
    assert np.array_equal(times, t_ns)  # each row once, in order


def test_record_reports_coverage_of_the_take(tmp_path: Path) -> None:
    """Both Kinects lose frames 30-44 of 90 (a lost stretch the mocap still covers): record
    says the body was observed on 75 of the take's 90 frames (83.3 %), against the mocap's
    span, as evaluate does; without mocap, against the sources' span, which is the same 90
    frames here (first to last row)."""
    motion = wave_motion(N_FRAMES, seed=4, noise_seed=0)
    kept = [k for k in range(N_FRAMES) if not 30 <= k < 45]
    for i in range(2):
        write_kinect_csv(tmp_path / f"k{i}.csv", motion, frames=kept)
    write_kinect_csv(tmp_path / "mocap.csv", motion)
    kinects = [(f"k{i}", tmp_path / f"k{i}.csv") for i in range(2)]
    calibration = identity_extrinsics(tmp_path, 2)
    create_session(tmp_path / "m", kinects, mocap=[("take", tmp_path / "mocap.csv")],
                   calibration=calibration)  # fmt: skip
    create_session(tmp_path / "s", kinects, calibration=calibration)
    for name, span in (("m", "mocap take"), ("s", "sources")):
        out = tmp_path / f"{name}.rrd"
        result = runner.invoke(app, ["record", str(tmp_path / name), "-o", str(out), "--json"])
        assert result.exit_code == 0, result.output
        coverage = json.loads(result.stdout)["coverage"]
        assert coverage["span"] == span and coverage["span_frames"] == N_FRAMES
        assert coverage["observed_frames"] == N_FRAMES - 15
        assert coverage["share"] == pytest.approx(75 / 90, abs=1e-4)
        result = runner.invoke(app, ["record", str(tmp_path / name), "-o", str(out)])
        assert result.exit_code == 0, result.output
        assert (f"coverage: observed on 75 of the 90 frames of the {span} span (83.3 %)"
                in result.stderr)  # fmt: skip
