"""Grid search against mocap: grid parsing and validation, a grid whose best value is known
(an absurd base noise makes every filter ignore its measurements), the written TOML files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_evaluate import KINECT_HZ, build_session, linear, mocap_of, sample_times
from typer.testing import CliRunner

from fusion import FusionConfig, FusionError
from kinlog.cli import app
from kinlog.config import load_config, save_config
from kinlog.errors import KinlogError
from kinlog.evaluate.run import SessionEvaluator
from kinlog.evaluate.tune import grid_configs, parse_grid, tune
from kinlog.session.directory import open_session

runner = CliRunner()
GOOD_R0, ABSURD_R0 = 0.03**2, 100.0  # m^2: Kinect-like noise, and 10 m of it


@pytest.fixture
def moving(tmp_path: Path) -> Path:
    """One clean Kinect on a body moving at 0.4 m/s: a filter that trusts its measurements
    (r0 = 9 cm^2) tracks it, one that distrusts them (r0 = 100 m^2) stays where it began."""
    times = sample_times(90, KINECT_HZ)
    return build_session(tmp_path, [linear(times)], mocap_of(3.0), name="moving")


def test_parse_grid_types_by_field() -> None:
    grid = parse_grid(
        [
            "r0 = 0.0009, 100",
            "consensus_scoring=true,False",
            "motion_model=position,constant_velocity",
            "q_accel=1,1",
        ]
    )
    assert grid == {
        "r0": (0.0009, 100.0),
        "consensus_scoring": (True, False),
        "motion_model": ("position", "constant_velocity"),
        "q_accel": (1.0,),
    }
    assert isinstance(grid["q_accel"][0], float)


@pytest.mark.parametrize(
    ("spec", "error", "message"),
    [
        ("r_zero=1", KinlogError, "unknown fusion config key 'r_zero'"),
        ("r0=abc", KinlogError, "'abc' is not a number"),
        ("r0=-1", FusionError, "'r0' must be > 0"),
        ("consensus_scoring=yes", KinlogError, "not true or false"),
        ("motion_model=spline", FusionError, "motion_model"),
        ("r0", KinlogError, "KEY=V1,V2"),
    ],
)
def test_parse_grid_refuses(spec: str, error: type[Exception], message: str) -> None:
    with pytest.raises(error, match=message):
        parse_grid([spec])
    with pytest.raises(KinlogError, match="twice"):
        parse_grid(["r0=1", "r0=2"])


def test_grid_configs_is_the_product_in_grid_order() -> None:
    combos = grid_configs(FusionConfig(theta_f=0.1), {"r0": (1.0, 2.0), "q_accel": (3.0, 4.0)})
    assert [values for values, _ in combos] == [
        {"r0": 1.0, "q_accel": 3.0},
        {"r0": 1.0, "q_accel": 4.0},
        {"r0": 2.0, "q_accel": 3.0},
        {"r0": 2.0, "q_accel": 4.0},
    ]
    assert all(c.theta_f == 0.1 and c.r0 == v["r0"] for v, c in combos)


def test_tune_finds_the_sane_r0_and_ties_go_to_the_first(moving: Path) -> None:
    evaluator = SessionEvaluator(open_session(moving))
    grid = {"r0": (ABSURD_R0, GOOD_R0)}
    # default's q pinned at 1: its adaptive q would learn this linear motion's velocity in the
    # first frames (q starts at 300) and extrapolate it even with measurements ignored
    fixed_q = FusionConfig(adaptive_q_start=1.0, adaptive_q_min=1.0, adaptive_q_max=1.0)
    result = tune([evaluator], ["centre_kf", "default", "centre"], grid, fixed_q)
    for method in ("centre_kf", "default"):
        ranking = result.rankings[method]
        assert result.best(method).values == {"r0": GOOD_R0}
        assert ranking[0].mean_cm < 1.0 < 10.0 < ranking[1].mean_cm
    # The raw centre sensor reads no r0: both candidates tie and the first in the grid wins.
    tie = result.rankings["centre"]
    assert tie[0].mean_cm == tie[1].mean_cm and tie[0].values == {"r0": ABSURD_R0}


def test_cli_tune_writes_each_best_and_evaluate_reads_them(moving: Path, tmp_path: Path):
    out = tmp_path / "tuned"
    args = [
        "tune",
        str(moving),
        "--grid",
        f"r0={ABSURD_R0},{GOOD_R0}",
        "--grid",
        "theta_f=0.06",
        "--methods",
        "centre_kf,paper",
        "-o",
        str(out),
        "--json",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["grid"] == {"r0": [ABSURD_R0, GOOD_R0], "theta_f": [0.06]}
    for method in ("centre_kf", "paper"):
        entry = doc["methods"][method]
        assert entry["best"] == {"r0": GOOD_R0, "theta_f": 0.06}
        assert len(entry["ranking"]) == 2
        assert load_config(Path(entry["file"])).r0 == GOOD_R0
    assert sorted(p.name for p in out.iterdir()) == ["best_centre_kf.toml", "best_paper.toml"]
    # evaluate --tuned runs each method with its own file: the tuned score comes back.
    save_config(FusionConfig(r0=ABSURD_R0), out / "best_paper.toml")
    result = runner.invoke(
        app,
        ["evaluate", str(moving), "--methods", "centre_kf,paper", "--tuned", str(out), "--json"],
    )
    assert result.exit_code == 0, result.output
    scores = {m: v["mean_cm"] for m, v in json.loads(result.stdout)["methods"].items()}
    assert scores["centre_kf"] == pytest.approx(doc["methods"]["centre_kf"]["mean_cm"])
    assert scores["paper"] == pytest.approx(doc["methods"]["paper"]["ranking"][1]["mean_cm"])


def test_cli_tune_prints_the_ranking(moving: Path, tmp_path: Path) -> None:
    result = runner.invoke(
        app,
        [
            "tune",
            str(moving),
            "--grid",
            f"r0={ABSURD_R0},{GOOD_R0}",
            "--methods",
            "centre_kf",
            "-o",
            str(tmp_path / "t"),
        ],
    )
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith("**centre_kf**: best ") and "r0=0.0009" in lines[0]
    assert lines[2] == "| rank | r0 | mean cm |"
    assert lines[4].startswith("| 1 | 0.0009 |") and lines[5].startswith("| 2 | 100.0 |")


def test_cli_tune_errors_are_one_line(moving: Path, tmp_path: Path) -> None:
    out = tmp_path / "t"
    result = runner.invoke(app, ["tune", str(moving), "--grid", "bogus=1", "-o", str(out)])
    assert result.exit_code == 1 and "unknown fusion config key 'bogus'" in result.stderr
    assert result.stderr.count("\n") == 1 and not out.exists()


def test_cli_tune_holds_a_session_out_and_scores_the_best_there(tmp_path: Path) -> None:
    """Two sessions, ``a`` and ``b``: with ``--holdout b`` the ranking is ``a``'s alone, and
    ``b`` is scored with each method's best from ``a``, the same as evaluating it there."""
    times = sample_times(90, KINECT_HZ)
    a = build_session(tmp_path, [linear(times)], mocap_of(3.0), name="a")
    b = build_session(tmp_path, [linear(times)], mocap_of(3.0), name="b")
    out = tmp_path / "tuned"
    grid = ["--grid", f"r0={ABSURD_R0},{GOOD_R0}", "--methods", "centre_kf", "-o", str(out)]
    result = runner.invoke(app, ["tune", str(a), str(b), *grid, "--holdout", "b", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    entry = doc["methods"]["centre_kf"]
    assert entry["best"] == {"r0": GOOD_R0}
    assert list(entry["ranking"][0]["per_session_cm"]) == ["a"]  # b took no part
    held = doc["holdout"]["centre_kf"]
    evaluated = runner.invoke(
        app, ["evaluate", str(b), "--methods", "centre_kf", "--tuned", str(out), "--json"]
    )
    score = json.loads(evaluated.stdout)["methods"]["centre_kf"]["mean_cm"]
    assert held["b"] == pytest.approx(score) and held["mean"] == pytest.approx(score)
    markdown = runner.invoke(app, ["tune", str(a), str(b), *grid, "--holdout", "b"])
    assert "**held out**" in markdown.stdout and "| centre_kf |" in markdown.stdout
    wrong = runner.invoke(app, ["tune", str(a), str(b), *grid, "--holdout", "c"])
    assert wrong.exit_code != 0 and "no session's name" in wrong.output
