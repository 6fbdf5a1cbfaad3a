"""The Kinect simulator: each failure model alone, the rig geometry, the session it writes
(manifest, truth, flags), and the CLI on every built-in motion and both shared BVH files."""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from converters.arrow_file import ArrowReader
from converters.schema import positions_array, tracking_array
from converters.skeletons import KINECT_V2
from kinlog.cli import app
from kinlog.errors import KinlogError
from kinlog.session.directory import load_calibration, open_session
from kinlog.simulate.motion import BUILTIN_MOTIONS, builtin_motion, torso_forward
from kinlog.simulate.rig import Rig
from kinlog.simulate.sensor import (
    SensorModel,
    _ray_capsule_distance2,
    occluded_joints,
    run_starts,
    simulate_sensor,
)
from kinlog.simulate.writer import simulate_session

runner = CliRunner()
IDX = {name: i for i, name in enumerate(KINECT_V2.joints)}
LEFT = [a for a, _ in KINECT_V2.left_right]
RIGHT = [b for _, b in KINECT_V2.left_right]
POSES = Rig().poses()


def truth_in_camera(motion, run, pose: np.ndarray) -> np.ndarray:
    """The true joints at the run's capture times in the camera frame, computed here."""
    world = motion.sample(run.true_ns / 1e9)
    return np.einsum("ij,fki->fkj", pose[:3, :3], world - pose[:3, 3])


@pytest.fixture(scope="module")
def cross_arms():
    return builtin_motion("cross_arms", 20.0, seed=2)


@pytest.fixture(scope="module")
def spin():
    return builtin_motion("spin", 20.0, seed=1)


def test_rig_stands_the_reference_in_front_with_kinect_axes() -> None:
    rig = Rig()
    assert rig.names == ["kinect1", "kinect2", "kinect3", "kinect4", "kinect5"]
    assert rig.reference == 2
    np.testing.assert_allclose(POSES[2, :3, 3], [0, 1.3, 3])
    np.testing.assert_allclose(POSES[0, :3, 3], [-3, 1.3, 0], atol=1e-12)
    for pose in POSES:
        rot = pose[:3, :3]
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1)
        aim = np.array([0, 1.0, 0]) - pose[:3, 3]
        np.testing.assert_allclose(rot[:, 2], aim / np.linalg.norm(aim))  # z toward the subject
        assert rot[1, 1] > 0.99  # y up
    # The subject faces the reference: their left shoulder is on the sensor's right (x < 0).
    motion = builtin_motion("cross_arms", 1.0)
    run = simulate_sensor(motion, POSES[2], 2, SensorModel().only(), 0, True)
    assert run.positions[0, IDX["ShoulderLeft"], 0] < 0 < run.positions[0, IDX["ShoulderRight"], 0]
    assert run.positions[0, IDX["Head"], 1] > run.positions[0, IDX["SpineBase"], 1]
    with pytest.raises(KinlogError, match="at least one sensor"):
        Rig(sensors=0)


def test_perfect_sensor_reports_the_truth(cross_arms) -> None:
    model = SensorModel().only()
    assert model.switches() == ["field_of_view", "noise", "bias", "occlusion", "swaps",
                                "body_loss", "drops", "clock_offsets", "jitter"]  # fmt: skip
    for i in (0, 2):
        run = simulate_sensor(cross_arms, POSES[i], i, model, 0, i == 2)
        np.testing.assert_allclose(run.positions, truth_in_camera(cross_arms, run, POSES[i]),
                                   atol=1e-9)  # fmt: skip
        assert (run.tracking == 2).all() and run.present.all()
        np.testing.assert_array_equal(run.device_ns, run.true_ns)
        assert len(np.unique(run.body_id)) == 1 and run.offset_ns == 0


def test_occlusion_off_means_no_inferred_joints(cross_arms) -> None:
    for i in range(5):
        run = simulate_sensor(cross_arms, POSES[i], i, SensorModel().without("occlusion"), 0,
                              i == 2)  # fmt: skip
        assert not (run.tracking == 1).any() and not run.occluded.any()


def test_occlusion_geometry() -> None:
    """A forearm capsule between the camera and a wrist hides it; beside it, or in front of
    it, it does not; a capsule never hides its own end joints."""
    pose = np.tile([0.0, 0.0, 3.0], (1, 25, 1))  # every joint at one spot 3 m out
    pose[0, IDX["ElbowRight"]] = [-0.2, 0.0, 2.5]
    pose[0, IDX["WristRight"]] = [0.2, 0.0, 2.5]  # the right forearm crosses the ray at 2.5 m
    pose[0, IDX["WristLeft"]] = [0.0, 0.0, 3.0]  # behind it: hidden
    pose[0, IDX["HandLeft"]] = [0.0, 0.2, 3.0]  # the ray passes 8 cm above it: seen
    pose[0, IDX["HandTipLeft"]] = [0.0, 0.0, 2.2]  # in front of it: seen
    for j in ("SpineBase", "SpineMid", "SpineShoulder", "Neck", "Head", "ShoulderLeft",
              "ShoulderRight", "HipLeft", "HipRight"):  # fmt: skip
        pose[0, IDX[j]] = [1.0 + 0.01 * IDX[j], 2.0, 3.0]  # the trunk well aside
    hidden = occluded_joints(pose, SensorModel())[0]
    assert hidden[IDX["WristLeft"]] and not hidden[IDX["HandLeft"]]
    assert not hidden[IDX["HandTipLeft"]] and not hidden[IDX["WristRight"]]
    assert not occluded_joints(pose, SensorModel(occlusion=False)).any()
    # The closed-form ray-capsule distance against a brute-force one.
    rng = np.random.default_rng(0)
    q, a, d = rng.normal(size=(3, 500, 3))
    grid = np.linspace(0, 1, 201)
    brute = np.min([np.linalg.norm(s * q - (a + t * d), axis=1) for s in grid for t in grid],
                   axis=0)  # fmt: skip
    dot = lambda x, y: np.sum(x * y, axis=1)  # noqa: E731
    exact = np.sqrt(np.maximum(_ray_capsule_distance2(dot(q, q), dot(q, a), dot(q, d), dot(a, a),
                                                      dot(a, d), dot(d, d)), 0))  # fmt: skip
    assert np.all(exact <= brute + 1e-12) and np.all(brute - exact < 0.02)


@pytest.mark.parametrize("mode", ["held", "drift", "depth"])
def test_occlusion_alone_infers_hidden_joints_with_each_error(cross_arms, mode: str) -> None:
    weights = {f"{m}_weight": float(m == mode) for m in ("held", "drift", "depth")}
    model = replace(SensorModel().only("occlusion"), **weights)
    run = simulate_sensor(cross_arms, POSES[0], 0, model, 0, False)
    truth = truth_in_camera(cross_arms, run, POSES[0])
    inferred = run.tracking == 1
    assert inferred.mean() > 0.05
    np.testing.assert_array_equal(inferred, run.occluded)  # all in view here
    np.testing.assert_allclose(run.positions[~inferred], truth[~inferred], atol=1e-9)
    frames, joints = np.nonzero(inferred)
    start = run_starts(inferred)[frames, joints]
    got, true = run.positions[frames, joints], truth[frames, joints]
    if mode == "held":
        later = start > 0
        np.testing.assert_allclose(got[later], truth[start[later] - 1, joints[later]])
    elif mode == "drift":
        parent = {c: p for p, c in KINECT_V2.bones}
        target = truth[frames, [parent.get(j, IDX["SpineMid"]) for j in joints]]
        share = np.linalg.norm(got - true, axis=1) / np.linalg.norm(target - true, axis=1)
        assert share.max() <= model.drift_max + 1e-9
        np.testing.assert_allclose(np.cross(got - true, target - true), 0, atol=1e-9)
    else:
        shift = np.linalg.norm(true, axis=1) - np.linalg.norm(got, axis=1)
        assert shift.min() >= 0.5 * model.wrong_depth_m - 1e-9
        assert shift.max() <= 1.5 * model.wrong_depth_m + 1e-9
        np.testing.assert_allclose(np.cross(got, true), 0, atol=1e-9)  # along the ray


def facing_away_here(motion, run, pose: np.ndarray, degrees: float) -> np.ndarray:
    world = motion.sample(run.true_ns / 1e9)
    to_sensor = pose[:3, 3] - world[:, IDX["SpineBase"]]
    angle = np.degrees(np.arctan2(to_sensor[:, 0], to_sensor[:, 2])
                       - np.arctan2(*torso_forward(world)[:, [0, 2]].T))  # fmt: skip
    return np.abs((angle + 180) % 360 - 180) > degrees


def test_swaps_only_swapped_frames_are_exactly_those_facing_away(spin) -> None:
    model = replace(SensorModel().only("swaps"), swap_probability=1.0)
    for i in range(5):
        run = simulate_sensor(spin, POSES[i], i, model, 0, i == 2)
        away = facing_away_here(spin, run, POSES[i], model.facing_away_deg)
        assert 0.3 < away.mean() < 0.6  # a spin turns its back on every sensor
        np.testing.assert_array_equal(run.swapped, away)
        np.testing.assert_array_equal(run.facing_away, away)
        truth = truth_in_camera(spin, run, POSES[i])
        np.testing.assert_allclose(run.positions[away][:, LEFT], truth[away][:, RIGHT], atol=1e-9)
        np.testing.assert_allclose(run.positions[~away], truth[~away], atol=1e-9)
    # With a probability, whole facing-away episodes are swapped or not.
    run = simulate_sensor(spin, POSES[0], 0, replace(model, swap_probability=0.5), 0, False)
    starts = run_starts(run.facing_away)
    assert not (run.swapped & ~run.facing_away).any()
    for start in np.unique(starts[starts >= 0]):
        assert len(set(run.swapped[starts == start])) == 1


def test_noise_only_matches_sigma_of_depth(cross_arms) -> None:
    model = SensorModel().only("noise")
    run = simulate_sensor(cross_arms, POSES[1], 1, model, 0, False)
    truth = truth_in_camera(cross_arms, run, POSES[1])
    error = run.positions - truth
    ray = truth / np.linalg.norm(truth, axis=2, keepdims=True)
    sigma = model.noise_a_m + model.noise_b_per_m * truth[..., 2] ** 2
    along = np.sum(error * ray, axis=2)
    assert np.std(along / sigma) == pytest.approx(1.0, rel=0.03)
    across = np.linalg.norm(error - along[..., None] * ray, axis=2)
    # Two lateral axes of std ratio * sigma: E|across|^2 = 2 (ratio sigma)^2.
    lateral = across / (model.lateral_noise_ratio * sigma)
    assert np.mean(lateral**2) == pytest.approx(2, rel=0.05)
    assert (run.tracking == 2).all()


def test_bias_only_is_slow_and_of_its_sigma() -> None:
    motion = builtin_motion("punch", 240.0)
    model = SensorModel().only("bias")
    run = simulate_sensor(motion, POSES[2], 2, model, 5, True)
    error = run.positions - truth_in_camera(motion, run, POSES[2])
    assert np.std(error) == pytest.approx(model.bias_sigma_m, rel=0.15)
    lag = int(model.bias_tau_s * model.rate_hz)
    flat = error.reshape(len(error), -1)
    corr = [np.corrcoef(flat[:-k, c], flat[k:, c])[0, 1] for k in (1, lag) for c in range(75)]
    assert np.mean(corr[:75]) > 0.99
    assert np.mean(corr[75:]) == pytest.approx(np.exp(-1), abs=0.12)


def test_field_of_view_only(cross_arms) -> None:
    model = SensorModel().only("field_of_view")
    run = simulate_sensor(cross_arms, POSES[2], 2, model, 0, True)
    assert (run.tracking == 2).all()  # 3 m out, the whole body is in view
    near = Rig(radius_m=1.2, height_m=1.3).poses()
    run = simulate_sensor(cross_arms, near[2], 2, model, 0, True)
    truth = truth_in_camera(cross_arms, run, near[2])
    h = np.degrees(np.abs(np.arctan2(truth[..., 0], truth[..., 2])))
    v = np.degrees(np.abs(np.arctan2(truth[..., 1], truth[..., 2])))
    expected = (h <= 35.3) & (v <= 30.0) & (truth[..., 2] >= 0.5) & (truth[..., 2] <= 4.5)
    assert expected[:, IDX["FootLeft"]].mean() < 0.1  # the feet are below the view at 1.2 m
    np.testing.assert_array_equal(run.tracking == 2, expected)
    np.testing.assert_array_equal(run.tracking == 0, ~expected)
    far = Rig(radius_m=5.0).poses()  # beyond 4.5 m: nothing tracked, no body
    run = simulate_sensor(cross_arms, far[2], 2, model, 0, True)
    assert not run.in_view.any() and not run.present.any()


def test_body_loss_only_leaves_gaps_and_new_ids(cross_arms) -> None:
    model = replace(SensorModel().only("body_loss"), body_loss_per_min=12.0)
    run = simulate_sensor(cross_arms, POSES[2], 2, model, 3, True)
    assert 0.05 < run.body_lost.mean() < 0.6
    np.testing.assert_array_equal(run.present, ~run.body_lost)
    ids = run.body_id[run.present]
    episodes = np.unique(run_starts(run.present)[run.present])
    assert len(np.unique(ids)) == len(episodes) >= 2
    assert (np.diff(ids) >= 0).all()
    for start in episodes:
        assert len(set(run.body_id[run_starts(run.present) == start])) == 1


def test_drops_only_and_clocks_only(cross_arms) -> None:
    run = simulate_sensor(cross_arms, POSES[1], 1, SensorModel().only("drops"), 0, False)
    assert 0.002 < run.dropped.mean() < 0.03
    np.testing.assert_array_equal(run.present, ~run.dropped)
    assert len(np.unique(run.body_id)) == 1
    model = SensorModel().only("clock_offsets", "jitter")
    offsets = [simulate_sensor(cross_arms, POSES[i], i, model, 0, i == 2) for i in range(5)]
    assert offsets[2].offset_ns == 0
    assert all(0 < abs(r.offset_ns) <= 2e9 for i, r in enumerate(offsets) if i != 2)
    jitter = offsets[0].device_ns - offsets[0].true_ns - offsets[0].offset_ns
    assert np.std(jitter) == pytest.approx(1e6, rel=0.1)


def test_failure_streams_are_independent_and_reproducible(spin) -> None:
    full = simulate_sensor(spin, POSES[0], 0, SensorModel(), 7, False)
    again = simulate_sensor(spin, POSES[0], 0, SensorModel(), 7, False)
    quiet = simulate_sensor(spin, POSES[0], 0, SensorModel().without("noise", "bias"), 7, False)
    other = simulate_sensor(spin, POSES[0], 0, SensorModel(), 8, False)
    np.testing.assert_array_equal(full.positions, again.positions)
    for name in ("swapped", "body_lost", "dropped", "device_ns", "body_id"):
        np.testing.assert_array_equal(getattr(full, name), getattr(quiet, name))
    assert not np.array_equal(full.positions, other.positions)
    with pytest.raises(KinlogError, match="no failure model 'gremlins'"):
        SensorModel().without("gremlins")
    with pytest.raises(KinlogError, match="'drop_rate' must be >= 0"):
        SensorModel(drop_rate=-0.1)
    with pytest.raises(KinlogError, match="unknown sensor model key"):
        SensorModel.from_dict({"nosie": True})


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("sim") / "walk"
    summary = simulate_session(folder, builtin_motion("walk_circle", 6.0), seed=4)
    return folder, summary


def test_session_manifest_files_and_truth(session) -> None:
    folder, summary = session
    s = open_session(folder)
    m = s.manifest
    assert m.reference == "kinect3" and [k.name for k in m.kinects] == Rig().names
    assert [x.name for x in m.mocap] == ["mocap"] and m.mocap[0].joint_map == {}
    ref = m.source("kinect3")
    np.testing.assert_allclose(ref.to_global, np.eye(4), atol=1e-12)
    to_ref = np.linalg.inv(POSES[2])
    np.testing.assert_allclose(m.source("mocap").to_global, to_ref)
    np.testing.assert_allclose(m.source("kinect1").to_global, to_ref @ POSES[0])
    offsets = tomllib.loads((folder / "truth" / "clock_offsets.toml").read_text())
    for spec in m.kinects:
        assert spec.clock_offset_ns == -offsets[spec.name]["device_minus_true_ns"]
        meta, table = s.source(spec.name)
        assert meta.coordinates == "kinect_v2_camera" and meta.rate_hz == 30
        assert meta.source_format == "kinlog_simulated"
        assert table.num_rows == summary["sources"][spec.name]["rows"]
    meta, mocap = s.source("mocap")
    assert meta.coordinates == "bvh_y_up" and meta.rate_hz == 120 and mocap.num_rows == 721
    assert (tracking_array(mocap) == 2).all()
    flags = pq.read_table(folder / "truth" / "flags.parquet")
    assert flags.num_rows == 5 * 181
    assert set(flags.column_names) >= {"frame", "sensor", "occluded", "swapped", "body_lost",
                                       "facing_away", "in_view", "present"}  # fmt: skip
    kinect1 = flags.filter(np.array(flags["sensor"].to_pylist()) == "kinect1")
    written = np.flatnonzero(kinect1["present"].to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(s.source("kinect1")[1]["frame"].to_numpy(), written)
    doc = tomllib.loads((folder / "truth" / "simulation.toml").read_text())
    assert doc["motion"] == "walk_circle" and doc["seed"] == 4 and doc["rig"]["sensors"] == 5


def test_sync_with_manifest_offsets_pairs_frames_within_a_few_ms(session) -> None:
    folder, _ = session
    result = runner.invoke(app, ["sync", str(folder), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["grid"]["rate_hz"] == pytest.approx(30)
    for pair in report["pairs"].values():
        assert pair["matched"] > 50
        assert abs(pair["median_ms"]) < 1.0 and max(-pair["min_ms"], pair["max_ms"]) < 8.0


def test_calibrated_transforms_agree_with_the_mocap(tmp_path: Path) -> None:
    motion = builtin_motion("kick", 3.0)
    model = replace(SensorModel().only("clock_offsets"), mocap_noise_m=0.0)
    simulate_session(tmp_path / "s", motion, model=model, seed=2)
    s = open_session(tmp_path / "s")
    spec = s.manifest.source("mocap")
    mocap = positions_array(s.source("mocap")[1]).astype(float)
    world_in_ref = mocap[::4] @ spec.to_global[:3, :3].T + spec.to_global[:3, 3]  # 120 -> 30 Hz
    for group, k in zip(s.frames(), range(len(world_in_ref)), strict=False):
        np.testing.assert_allclose(group.positions, np.broadcast_to(world_in_ref[k], (5, 25, 3)),
                                   atol=2e-5)  # fmt: skip


def test_no_calibration_keeps_the_truth_aside(tmp_path: Path) -> None:
    motion = builtin_motion("punch", 2.0)
    simulate_session(tmp_path / "cal", motion, seed=9)
    simulate_session(tmp_path / "raw", motion, seed=9, calibrated=False)
    calibrated, raw = (open_session(tmp_path / n).manifest for n in ("cal", "raw"))
    for spec in raw.sources:
        np.testing.assert_array_equal(spec.to_global, np.eye(4))
        assert spec.clock_offset_ns == 0
    truth = tmp_path / "raw" / "truth"
    extrinsics = load_calibration(truth / "extrinsics.toml", [s.name for s in raw.sources])
    offsets = tomllib.loads((truth / "clock_offsets.toml").read_text())
    for spec in calibrated.sources:
        np.testing.assert_allclose(extrinsics[spec.name], spec.to_global, atol=1e-12)
        if spec.role == "kinect":
            assert offsets[spec.name]["clock_offset_ns"] == spec.clock_offset_ns
    assert (truth / "flags.parquet").is_file()


MOTIONS = [*sorted(BUILTIN_MOTIONS), "npybvh_cmu_example.bvh",
           "pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh"]  # fmt: skip


@pytest.mark.parametrize("motion", MOTIONS)
def test_cli_simulate_then_inspect_and_fuse(tmp_path: Path, request, motion: str) -> None:
    if motion.endswith(".bvh"):
        motion = str(request.getfixturevalue("shared_data") / "bvh" / motion)
    out = tmp_path / "session"
    result = runner.invoke(app, ["simulate", motion, "-o", str(out), "--duration", "3",
                                 "--seed", "1", "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert set(summary["sources"]) == {*Rig().names, "mocap"}
    for name in Rig().names:
        shares = summary["sources"][name]
        assert {"inferred_joints", "swapped_frames", "lost_frames"} <= set(shares)
    result = runner.invoke(app, ["inspect", str(out), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert len(doc["sources"]) == 6 and doc["session"]["reference"] == "kinect3"
    result = runner.invoke(app, ["fuse", str(out), "-o", str(tmp_path / "fused.arrow"), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["frames"] > 10
    with ArrowReader(tmp_path / "fused.arrow") as reader:
        assert reader.read_all().num_rows == json.loads(result.stdout)["frames"]


def test_cli_switches_model_file_and_errors(tmp_path: Path) -> None:
    model = tmp_path / "model.toml"
    model.write_text("[sensor_model]\ndrop_rate = 0.0\nswap_probability = 1.0\n")
    result = runner.invoke(app, ["simulate", "spin", "-o", str(tmp_path / "a"), "--duration", "2",
                                 "--model", str(model), "--off", "occlusion", "--off", "body_loss",
                                 "--sensors", "3", "--arc", "120", "--no-calibration",
                                 "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["reference"] == "kinect2" and not summary["calibrated"]
    assert all(summary["sources"][f"kinect{i}"]["inferred_joints"] == 0 for i in (1, 2, 3))
    assert all(summary["sources"][f"kinect{i}"]["dropped_frames"] == 0 for i in (1, 2, 3))
    model.write_text("nosie = true\n")
    for args, words in (
        (["moonwalk", "-o", str(tmp_path / "b")], "neither a built-in motion"),
        (["spin", "-o", str(tmp_path / "a")], "exists and is not empty"),
        (["spin", "-o", str(tmp_path / "c"), "--off", "gremlins"], "no failure model 'gremlins'"),
        (["spin", "-o", str(tmp_path / "d"), "--model", str(model)], "unknown sensor model key"),
        (["spin", "-o", str(tmp_path / "e"), "--radius", "-1"], "positive radius"),
    ):  # fmt: skip
        result = runner.invoke(app, ["simulate", *args])
        lines = result.stderr.strip().splitlines()
        assert result.exit_code == 1 and len(lines) == 1 and words in lines[0], result.output
    assert not (tmp_path / "c").exists()
