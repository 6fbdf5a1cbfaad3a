"""Evaluation against mocap on hand-made sessions whose errors are known by construction.

Every expected value here is computed by hand (or by numpy from the construction), never by
the code under test: a constant 3 cm offset scores 3 cm, a 60 ms gap in mocap is skipped, the
manifest's clock offset and transform of the mocap are applied, alignment finds a known
rotation, a parabola's jitter is its acceleration.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from converters.arrow_file import write_arrow
from converters.base import ConversionReport
from converters.schema import StreamMeta, build_batch, make_schema
from converters.skeletons import KINECT_V2, SkeletonModel
from fusion import FusionConfig, make_method
from kinlog.cli import app
from kinlog.errors import KinlogError
from kinlog.evaluate.run import EvalOptions, SessionEvaluation, SessionEvaluator
from kinlog.evaluate.truth import blend, bracket, mocap_truth
from kinlog.session.directory import create_session, open_session

runner = CliRunner()
MS = 1_000_000
KINECT_HZ, MOCAP_HZ = 30.0, 120.0
N_EVAL = len(KINECT_V2.evaluation)  # 16
# A fixed pose 2.5 m in front of the sensor, 25 distinct joints.
POSE = np.random.default_rng(3).uniform(-0.4, 0.4, (KINECT_V2.n_joints, 3)) + np.array([0, 0, 2.5])
VELOCITY = np.array([0.4, 0.0, 0.0])  # m/s
OFFSET_3CM = np.array([0.018, 0.024, 0.0])  # |.| = 3 cm (a 3-4-5 triangle)
METHOD_MD = (
    "default",
    "default_noswap",
    "paper",
    "centre",
    "centre_kf",
    "average",
    "confidence_average",
    "gated",
    "smoothed",
)


def sample_times(n: int, rate_hz: float) -> np.ndarray:
    """Times (ns) of n samples at ``rate_hz`` from 0, as the grid rounds them."""
    return np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)


def linear(times_ns: np.ndarray, velocity: np.ndarray = VELOCITY) -> np.ndarray:
    """(n, 25, 3) the pose translated at constant ``velocity``."""
    return POSE + (times_ns / 1e9)[:, None, None] * velocity


def write_stream(
    path: Path,
    times_ns: np.ndarray,
    positions: np.ndarray,
    tracking: np.ndarray | None = None,
    skeleton: SkeletonModel = KINECT_V2,
    rate_hz: float | None = None,
) -> Path:
    """A kinlog Arrow stream of one body; tracking 2 (present) unless given."""
    meta = StreamMeta(skeleton, "kinect_v2_camera", "test", path.name, "", "test", rate_hz)
    schema = make_schema(meta)
    n = len(times_ns)
    if tracking is None:
        tracking = np.full(positions.shape[:2], 2, dtype=np.uint8)
    batch = build_batch(
        schema, path.stem, np.arange(n), times_ns, np.zeros(n, np.int64), positions, tracking
    )
    write_arrow(path, schema, [batch], ConversionReport())
    return path


def build_session(
    tmp: Path,
    kinects: list[np.ndarray],
    mocap: tuple | None,
    name: str = "s",
    kinect_times: np.ndarray | None = None,
) -> Path:
    """A session of Kinects at 30 Hz (positions (n, 25, 3) each) and one mocap stream
    ``(times, positions[, tracking[, skeleton]])``."""
    folder = tmp / f"{name}-inputs"
    folder.mkdir()
    times = sample_times(len(kinects[0]), KINECT_HZ) if kinect_times is None else kinect_times
    sensors = [
        (f"k{i}", write_stream(folder / f"k{i}.arrow", times, p, rate_hz=KINECT_HZ))
        for i, p in enumerate(kinects)
    ]
    extra = []
    if mocap is not None:
        t, p, *rest = mocap
        tracking = rest[0] if rest else None
        skeleton = rest[1] if len(rest) > 1 else KINECT_V2
        extra = [("mocap", write_stream(folder / "mocap.arrow", t, p, tracking, skeleton))]
    create_session(tmp / name, sensors, extra, name=name)
    return tmp / name


def set_mocap(session_dir: Path, **changes: object) -> None:
    """Edit the mocap source's manifest entry (clock offset, to_global, joint map)."""
    session = open_session(session_dir)
    spec = session.manifest.source("mocap")
    session.manifest.with_source(replace(spec, **changes)).save(session_dir)


def run(
    session_dir: Path, methods: tuple[str, ...] = ("centre",), **options: object
) -> SessionEvaluation:
    evaluator = SessionEvaluator(open_session(session_dir), EvalOptions(**options))  # type: ignore[arg-type]
    return evaluator.run(dict.fromkeys(methods, FusionConfig()))


def mocap_of(n_seconds: float, motion=linear, rate_hz: float = MOCAP_HZ) -> tuple:
    times = sample_times(int(n_seconds * rate_hz) + 1, rate_hz)
    return times, motion(times)


# -- resampling, by hand ------------------------------------------------------------------


def test_bracket_interpolates_within_50ms_and_never_across_a_gap() -> None:
    times = np.array([0, 10, 20, 60, 110, 170]) * MS  # gaps: 40 ms, 50 ms, 60 ms
    targets = np.array([-1, 5, 10, 50, 100, 140, 170, 171]) * MS
    b = bracket(times, targets)
    # -1 ms: before the span; 171 ms: after it; 140 ms: inside the 60 ms gap.
    assert b.inside.tolist() == [False, True, True, True, True, False, True, False]
    assert b.lo[1] == 0 and b.hi[1] == 1 and b.weight[1] == pytest.approx(0.5)
    assert b.lo[2] == b.hi[2] == 1 and b.weight[2] == 0.0  # on a sample: that sample alone
    assert (b.lo[3], b.hi[3]) == (2, 3) and b.weight[3] == pytest.approx(30 / 40)
    assert (b.lo[4], b.hi[4]) == (3, 4) and b.weight[4] == pytest.approx(40 / 50)  # 50 ms: ok
    assert b.lo[6] == b.hi[6] == 5


def test_blend_is_linear_and_nan_where_a_bracketing_sample_is_missing() -> None:
    lo = np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    hi = np.array([[[4.0, 8.0, -4.0], [3.0, 3.0, 3.0]]])
    present = np.array([[True, True]])
    out = blend(np.array([0.25]), lo, hi, present, present)
    np.testing.assert_allclose(out[0], [[1.0, 2.0, -1.0], [1.5, 1.5, 1.5]])
    out = blend(np.array([0.25]), lo, hi, present, np.array([[True, False]]))
    assert np.isfinite(out[0, 0]).all() and np.isnan(out[0, 1]).all()


def test_empty_mocap_brackets_nothing() -> None:
    b = bracket(np.empty(0, np.int64), np.array([0, 5]))
    assert not b.inside.any()


# -- metrics on sessions with known errors --------------------------------------------------


def test_constant_3cm_offset_scores_3cm(tmp_path: Path) -> None:
    times = sample_times(90, KINECT_HZ)
    session = build_session(tmp_path, [linear(times) + OFFSET_3CM], mocap_of(3.0))
    result = run(session)
    o = result.methods["centre"].overall
    assert o.mean_cm == pytest.approx(3.0, abs=1e-4)
    assert o.std_cm == pytest.approx(0.0, abs=1e-4)
    assert o.rmse_cm == pytest.approx(3.0, abs=1e-4)
    assert (o.pck5, o.pck10) == (1.0, 1.0)
    assert o.samples == 90 * N_EVAL and o.coverage == 1.0
    per_joint = result.methods["centre"].per_joint
    assert list(per_joint) == [KINECT_V2.joints[j] for j in KINECT_V2.evaluation]
    assert all(s.mean_cm == pytest.approx(3.0, abs=1e-4) for s in per_joint.values())
    assert result.frames == result.frames_evaluated == 90
    assert result.alignment is None and result.unmapped == []


def test_known_error_sequence_mean_std_rmse_pck(tmp_path: Path) -> None:
    """Errors 1, 2, 6, 12 cm in turn: mean 5.25, RMSE sqrt(46.25), std sqrt(18.6875), half
    within 5 cm, three quarters within 10 cm."""
    times = sample_times(88, KINECT_HZ)
    errors_m = np.tile([0.01, 0.02, 0.06, 0.12], 22)
    direction = np.array([0.0, 0.6, 0.8])
    kinect = linear(times) + errors_m[:, None, None] * direction
    o = run(build_session(tmp_path, [kinect], mocap_of(3.0))).methods["centre"].overall
    assert o.mean_cm == pytest.approx(5.25, abs=1e-4)
    assert o.rmse_cm == pytest.approx(math.sqrt(46.25), abs=1e-4)
    assert o.std_cm == pytest.approx(math.sqrt(18.6875), abs=1e-4)
    assert (o.pck5, o.pck10) == (0.5, 0.75)


@pytest.mark.parametrize(("removed", "lost"), [(range(102, 107), 2), (range(102, 105), 0)])
def test_mocap_gap_over_50ms_is_not_interpolated(tmp_path: Path, removed: range, lost: int):
    """Mocap at 100 Hz with samples removed: 102..106 leaves 1010 -> 1070 ms (60 ms), which
    holds the grid frames at 1033.3 and 1066.7 ms; 102..104 leaves 1010 -> 1050 ms (40 ms)."""
    times = sample_times(90, KINECT_HZ)
    mocap_times = np.delete(sample_times(301, 100.0), list(removed))
    session = build_session(
        tmp_path, [linear(times) + OFFSET_3CM], (mocap_times, linear(mocap_times))
    )
    result = run(session)
    o = result.methods["centre"].overall
    assert o.samples == (90 - lost) * N_EVAL
    assert result.frames_evaluated == 90 - lost
    assert o.mean_cm == pytest.approx(3.0, abs=1e-4)  # the 40 ms gap interpolates correctly
    truth = mocap_truth(open_session(session))(times[29:34])
    assert np.isfinite(truth[[0, 1, 4]]).all()
    assert np.isnan(truth[[2, 3]]).all() == bool(lost)


def test_a_missing_mocap_joint_is_skipped_for_that_joint_only(tmp_path: Path) -> None:
    """KneeRight missing in the 100 Hz sample at 500 ms, where grid frame 15 falls exactly."""
    times = sample_times(90, KINECT_HZ)
    mocap_times = sample_times(301, 100.0)
    positions, tracking = linear(mocap_times), np.full((301, 25), 2, np.uint8)
    knee = KINECT_V2.index("KneeRight")
    positions[50, knee], tracking[50, knee] = np.nan, 0
    session = build_session(tmp_path, [linear(times)], (mocap_times, positions, tracking))
    per_joint = run(session).methods["centre"].per_joint
    assert per_joint["KneeRight"].samples == 89
    assert {s.samples for j, s in per_joint.items() if j != "KneeRight"} == {90}


def test_clock_offset_and_to_global_of_the_mocap_are_applied(tmp_path: Path) -> None:
    """Mocap in its own frame (90 deg about y, shifted) with a clock 250 ms ahead."""
    rot = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    shift = np.array([1.0, 0.0, 0.5])
    times = sample_times(90, KINECT_HZ)
    true_times = sample_times(361, MOCAP_HZ)
    local = (linear(true_times) - shift) @ rot  # global = local @ rot.T + shift
    session = build_session(tmp_path, [linear(times)], (true_times + 250 * MS, local))
    to_global = np.eye(4)
    to_global[:3, :3], to_global[:3, 3] = rot, shift
    set_mocap(session, clock_offset_ns=-250 * MS, to_global=to_global)
    assert run(session).methods["centre"].overall.mean_cm == pytest.approx(0.0, abs=1e-4)
    # Without the offset the truth lags 250 ms behind: 0.4 m/s * 0.25 s = 10 cm everywhere,
    # and the grid frames before the mocap starts (0 .. 233 ms, 8 frames) are not evaluated.
    set_mocap(session, clock_offset_ns=0)
    o = run(session).methods["centre"].overall
    assert o.mean_cm == pytest.approx(10.0, abs=1e-4)
    assert o.samples == (90 - 8) * N_EVAL


def test_joint_map_makes_joints_from_named_points_and_reports_the_unmapped(tmp_path: Path):
    """Mocap points in reverse order, SpineBase called Hips, no KneeRight, and KneeLeft only
    as two markers 10 cm apart on either side of it (their mean is the joint)."""
    knee, knee_left = KINECT_V2.index("KneeRight"), KINECT_V2.index("KneeLeft")
    order = [j for j in reversed(range(KINECT_V2.n_joints)) if j not in (knee, knee_left)]
    names = ["Hips" if KINECT_V2.joints[j] == "SpineBase" else KINECT_V2.joints[j] for j in order]
    markers = SkeletonModel("markers", (*names, "LKNE", "LKNEM"), ())
    times = sample_times(60, KINECT_HZ)
    mocap_times = sample_times(241, MOCAP_HZ)
    truth = linear(mocap_times)
    side = np.array([0.05, 0.0, 0.0])
    points = np.concatenate(
        [truth[:, order], truth[:, [knee_left]] + side, truth[:, [knee_left]] - side], axis=1
    )
    session = build_session(
        tmp_path, [linear(times) + OFFSET_3CM], (mocap_times, points, None, markers)
    )
    set_mocap(session, joint_map={"SpineBase": "Hips", "KneeLeft": {"LKNE": 1, "LKNEM": 1}})
    result = run(session)
    per_joint = result.methods["centre"].per_joint
    assert result.unmapped == ["KneeRight"]
    assert len(per_joint) == N_EVAL - 1 and "KneeRight" not in per_joint
    assert all(s.mean_cm == pytest.approx(3.0, abs=1e-4) for s in per_joint.values())
    assert per_joint["KneeLeft"].samples == per_joint["SpineBase"].samples == 60
    set_mocap(session, joint_map={"SpineBase": "Pelvis"})
    with pytest.raises(KinlogError, match="Pelvis"):
        run(session)


def test_alignment_recovers_a_known_rigid_transform_once(tmp_path: Path) -> None:
    """Mocap = R (10 deg about y) truth + t, uncalibrated: the fit is the inverse transform."""
    angle = math.radians(10.0)
    rot = np.array(
        [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]]
    )
    shift = np.array([0.2, 0.0, -0.1])
    times = sample_times(90, KINECT_HZ)
    mocap_times = sample_times(361, MOCAP_HZ)
    session = build_session(
        tmp_path, [linear(times), linear(times)], (mocap_times, linear(mocap_times) @ rot.T + shift)
    )
    assert run(session).methods["centre"].overall.mean_cm > 5.0
    result = run(session, ("centre", "average"), align_to="centre")
    a = result.alignment
    assert a is not None and a.reference == "centre"
    assert a.rotation_deg == pytest.approx(10.0, abs=1e-4)
    np.testing.assert_allclose(a.matrix[:3, :3], rot.T, atol=1e-6)
    np.testing.assert_allclose(a.matrix[:3, 3], -rot.T @ shift, atol=1e-5)
    assert a.residual_cm == pytest.approx(0.0, abs=1e-3)
    assert a.pairs == 90 * N_EVAL
    for method in ("centre", "average"):
        assert result.methods[method].overall.mean_cm == pytest.approx(0.0, abs=1e-3)


def test_jitter_of_a_parabola_is_its_acceleration(tmp_path: Path) -> None:
    """p = p0 + a t^2 / 2 with |a| = 0.5 m/s^2; chunks of 7 frames cross chunk boundaries."""
    accel = np.array([0.3, 0.0, 0.4])

    def parabola(t: np.ndarray) -> np.ndarray:
        return POSE + 0.5 * (t / 1e9)[:, None, None] ** 2 * accel

    times = sample_times(60, KINECT_HZ)
    session = build_session(tmp_path, [parabola(times)], mocap_of(2.0, parabola))
    metrics = run(session, chunk=7).methods["centre"]
    assert metrics.overall.jitter_ms2 == pytest.approx(0.5, rel=1e-2)
    assert all(s.jitter_ms2 == pytest.approx(0.5, rel=1e-2) for s in metrics.per_joint.values())


def test_bone_std_is_zero_for_a_rigid_motion_and_the_stretch_of_a_bone(tmp_path: Path) -> None:
    """The pose turning about y and drifting, the right ankle moved +-1 cm along the shin in
    turn: that bone's length std is 1 cm, every other bone's 0."""
    times = sample_times(60, KINECT_HZ)
    knee, ankle = KINECT_V2.index("KneeRight"), KINECT_V2.index("AnkleRight")
    shin = (POSE[ankle] - POSE[knee]) / np.linalg.norm(POSE[ankle] - POSE[knee])
    frames = []
    for k, t in enumerate(times / 1e9):
        pose = POSE - POSE.mean(0)
        pose[ankle] += (0.01 if k % 2 else -0.01) * shin
        c, s = math.cos(0.5 * t), math.sin(0.5 * t)
        turn = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        frames.append(pose @ turn.T + POSE.mean(0) + VELOCITY * t)
    metrics = run(build_session(tmp_path, [np.array(frames)], mocap_of(2.0))).methods["centre"]
    bones = metrics.per_bone_std_cm
    assert len(bones) == 15
    assert bones["KneeRight-AnkleRight"] == pytest.approx(1.0, abs=1e-3)
    assert max(v for b, v in bones.items() if b != "KneeRight-AnkleRight") < 1e-3
    assert metrics.bone_std_cm == pytest.approx(1.0 / 15, abs=1e-3)


# -- the command ---------------------------------------------------------------------------


def noisy_rig(tmp_path: Path, name: str, seed: int) -> Path:
    """Two Kinects seeing the linear motion with 1 cm noise, mocap at 120 Hz."""
    rng = np.random.default_rng(seed)
    times = sample_times(60, KINECT_HZ)
    kinects = [linear(times) + rng.normal(0, 0.01, (60, 25, 3)) for _ in range(2)]
    return build_session(tmp_path, kinects, mocap_of(2.0), name=name)


def test_cli_evaluate_json_and_markdown(tmp_path: Path) -> None:
    session = noisy_rig(tmp_path, "walk", 0)
    result = runner.invoke(app, ["evaluate", str(session), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert list(doc["methods"]) == list(METHOD_MD)  # every method of the method, in order
    assert doc["missing"] == []  # kept for scripts; every method is built
    for metrics in doc["methods"].values():
        assert 0.0 < metrics["mean_cm"] < 5.0 and metrics["std_cm"] > 0.0
        assert set(metrics["per_joint_cm"]) == {KINECT_V2.joints[j] for j in KINECT_V2.evaluation}
        assert {"rmse_cm", "pck5", "pck10", "jitter_ms2", "bone_std_cm"} <= set(metrics)
    assert doc["alignment"] == {"walk": None}
    assert doc["sessions"]["walk"]["frames"] == 60
    result = runner.invoke(app, ["evaluate", str(session), "--methods", "centre,average"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("| method |"))
    assert "| mean cm | std cm | RMSE cm | PCK@5cm | PCK@10cm |" in lines[header]
    assert [line.split("|")[1].strip() for line in lines[header + 2 : header + 4]] == [
        "centre",
        "average",
    ]
    assert not any("not implemented yet" in line for line in lines)


def test_cli_evaluate_several_sessions_aggregates_and_plots(tmp_path: Path) -> None:
    sessions = [noisy_rig(tmp_path, "walk", 0), noisy_rig(tmp_path, "wave", 1)]
    plots = tmp_path / "plots"
    args = [
        "evaluate",
        *map(str, sessions),
        "--methods",
        "centre,average",
        "--json",
        "--plots",
        str(plots),
        "--align",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert set(doc["sessions"]) == {"walk", "wave"}
    for method in ("centre", "average"):
        means = [doc["sessions"][s]["methods"][method]["mean_cm"] for s in ("walk", "wave")]
        assert doc["methods"][method]["mean_cm"] == pytest.approx(sum(means) / 2, abs=2e-4)
    assert doc["alignment"]["walk"]["reference"] == "default"
    pngs = sorted(p.name for p in plots.iterdir())
    assert pngs == ["fig1_mean_error.png", "fig2_KneeRight_walk.png"]
    assert all((plots / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    result = runner.invoke(app, ["evaluate", *map(str, sessions), "--methods", "centre", "--align"])
    assert "per motion" in result.stdout and "| centre |" in result.stdout
    assert result.stdout.count("aligned once to `default`: rotation ") == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--methods", "kalman"], "unknown method 'kalman'"),
        (["--methods", "centre,kalman"], "unknown method 'kalman'"),
        (["--plots", "PLOTS", "--joint", "Elbow"], "unknown joint 'Elbow'"),
        (["--joint", "KneeLeft"], "--plots"),
    ],
)
def test_cli_evaluate_errors_are_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    session = noisy_rig(tmp_path, "walk", 0)
    args = [str(tmp_path / a) if a == "PLOTS" else a for a in args]
    result = runner.invoke(app, ["evaluate", str(session), *args])
    assert result.exit_code == 1
    assert result.stderr.count("\n") == 1 and message in result.stderr


def test_cli_evaluate_session_without_mocap(tmp_path: Path) -> None:
    times = sample_times(30, KINECT_HZ)
    session = build_session(tmp_path, [linear(times)], None)
    result = runner.invoke(app, ["evaluate", str(session)])
    assert result.exit_code == 1
    assert result.stderr.startswith("kinlog: error: ") and "no mocap source" in result.stderr


# -- what is scored -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("scoring", "centre_kf_samples"), [("observed", 75), ("common", 75), ("all", 90)]
)
def test_predicted_only_frames_are_scored_apart(
    tmp_path: Path, scoring: str, centre_kf_samples: int
) -> None:
    """The Kinect loses the body for grid frames 30..44: the raw centre has no estimate there,
    centre_kf carries its prediction, which is scored only with ``all``, and kept apart."""
    kept = np.r_[0:30, 45:90]
    times = sample_times(90, KINECT_HZ)[kept]
    session = build_session(
        tmp_path, [linear(times) + OFFSET_3CM], mocap_of(3.0), kinect_times=times
    )
    result = run(session, ("centre", "centre_kf"), scoring=scoring)
    centre, centre_kf = result.methods["centre"], result.methods["centre_kf"]
    assert centre.overall.samples == 75 * N_EVAL
    assert centre.overall.coverage == pytest.approx(75 / 90)
    assert centre.overall.mean_cm == pytest.approx(3.0, abs=1e-4)
    assert centre.predicted.samples == 0
    assert centre_kf.overall.samples == centre_kf_samples * N_EVAL
    assert centre_kf.predicted.samples == 15 * N_EVAL
    assert centre_kf.predicted.coverage == pytest.approx(15 / 90)


def test_smoothed_is_scored_on_its_smoothed_track(tmp_path: Path) -> None:
    """The oracle: the smoothed track from fusion itself, scored by hand against the line."""
    times = sample_times(60, KINECT_HZ)
    noise = np.random.default_rng(5).normal(0, 0.01, (60, 25, 3))
    session_dir = build_session(tmp_path, [linear(times) + noise], mocap_of(2.0))
    session = open_session(session_dir)
    step = make_method("smoothed", FusionConfig(), 1, KINECT_V2.n_joints)
    for group in session.frames():
        step.step(group)
    track = step.finish()  # type: ignore[attr-defined]
    evaluation = list(KINECT_V2.evaluation)
    error = np.linalg.norm(track.position - linear(track.t_ns), axis=-1)[:, evaluation]
    result = run(session_dir, ("smoothed", "default"))
    assert result.methods["smoothed"].overall.mean_cm == pytest.approx(100 * error.mean(), abs=1e-3)
    assert result.methods["smoothed"].overall.mean_cm < result.methods["default"].overall.mean_cm
