"""Body association: two people, two calibrated sensors, one of them re-identifying a body."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from typer.testing import CliRunner

from kinlog.cli import app
from kinlog.errors import KinlogError
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import SampleMotion, wave_motion, write_ntu

runner = CliRunner()
N = 300


@pytest.fixture(scope="module")
def two_people(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("assoc")
    people = wave_motion(N, n_bodies=2, seed=2)  # person 2 stands 0.8 m aside, gone 100-150
    write_ntu(tmp / "a.skeleton", people, body_ids=[11, 22])
    # Sensor b, turned 90 degrees and 2 m away, loses person 1 at frame 200 and re-finds it
    # under a new id (as Kinects do); person 2 keeps its id.
    rot = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    shift = np.array([2.0, 0.0, 2.5])
    seen = (people.positions - shift) @ rot
    positions = np.stack([seen[:, 0], seen[:, 0], seen[:, 1]], axis=1)
    present = np.stack([np.arange(N) < 200, np.arange(N) >= 200, people.present[:, 1]], axis=1)
    tracking = people.tracking_state[:, [0, 0, 1]]
    write_ntu(tmp / "b.skeleton", SampleMotion(positions, tracking, present), body_ids=[5, 7, 6])
    to_global = np.eye(4)
    to_global[:3, :3], to_global[:3, 3] = rot, shift
    (tmp / "cal.toml").write_text(tomli_w.dumps({"b": {"matrix": to_global.tolist()}}))
    create_session(
        tmp / "s",
        [("a", tmp / "a.skeleton"), ("b", tmp / "b.skeleton")],
        calibration=tmp / "cal.toml",
    )
    return tmp / "s"


def test_people_are_told_apart_and_a_new_id_is_the_same_person(two_people: Path) -> None:
    result = runner.invoke(app, ["sync", str(two_people), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    bodies = {int(b): n for b, n in report["bodies"]["bodies"].items()}
    assert len(bodies) == 2  # two people, not four ids
    main = report["bodies"]["main"]
    assert bodies[main] == 2 * N  # person 1: every frame of both sensors, across b's re-id
    b = report["sources"]["b"]
    assert b["matched"] == N and b["unmatched"] == {
        "other body (not the fused subject)": int((np.arange(N) < 100).sum() + 150)
    }
    session = open_session(two_people)
    other = next(x for x in bodies if x != main)
    groups = list(session.frames(session.plan(body=other)))
    person2 = wave_motion(N, n_bodies=2, seed=2).positions[:, 1]
    k = 250
    np.testing.assert_allclose(groups[k].positions[0], person2[k], atol=1e-5)
    np.testing.assert_allclose(groups[k].positions[1], person2[k], atol=1e-5)
    assert not groups[120].valid.any()  # person 2 is away at frame 120
    with pytest.raises(KinlogError, match="no fused body 9"):
        session.plan(body=9)


def test_a_person_back_after_leaving_every_view_is_the_same_body(tmp_path: Path) -> None:
    """Gone from both sensors for 4 s, back 3 m further on under new ids: one fused body (the
    gate widens at 2 m/s while unseen); a second person appearing 6 m away is another."""
    walk = wave_motion(N, seed=4)
    positions = walk.positions.copy()
    positions[150:, 0] += np.array([3.0, 0.0, 0.0])  # walked on while out of view
    stranger = walk.positions[:, 0] + np.array([6.0, 0.0, 0.0])
    gone = (np.arange(N) >= 30) & (np.arange(N) < 150)
    both = np.stack([positions[:, 0], positions[:, 0], stranger], axis=1)
    present = np.stack([np.arange(N) < 30, np.arange(N) >= 150, np.arange(N) >= 200], axis=1)
    tracking = walk.tracking_state[:, [0, 0, 0]]
    # Sensor b stands 1 m to the side: its own frame is the global one shifted.
    for name, ids, offset in (("a", [1, 2, 3], 0.0), ("b", [7, 8, 9], 1.0)):
        seen = both - np.array([offset, 0.0, 0.0])
        write_ntu(tmp_path / f"{name}.skeleton", SampleMotion(seen, tracking, present), ids)
    shift = np.eye(4)
    shift[0, 3] = 1.0
    (tmp_path / "cal.toml").write_text(tomli_w.dumps({"b": {"matrix": shift.tolist()}}))
    session = create_session(
        tmp_path / "s",
        [("a", tmp_path / "a.skeleton"), ("b", tmp_path / "b.skeleton")],
        calibration=tmp_path / "cal.toml",
    )
    bodies = session.association().observations
    assert gone.sum() == 120 and sorted(bodies.values()) == [2 * 100, 2 * 180]
    plan = session.plan()
    assert (plan.rows >= 0).sum() == 2 * 180  # frames 0-29 and 150-299, both sensors


def test_record_all_bodies_logs_each_person_under_its_id(two_people: Path, tmp_path: Path):
    from rrd_helpers import read_rrd

    out = tmp_path / "two.rrd"
    result = runner.invoke(app, ["record", str(two_people), "-o", str(out), "--all-bodies"])
    assert result.exit_code == 0, result.output
    columns, _, _ = read_rrd(out)
    session = open_session(two_people)
    main = session.association().main
    (other,) = [b for b in session.association().observations if b != main]
    fused = columns[f"/world/fused/body_{other}/skeleton"]
    person2 = wave_motion(N, n_bodies=2, seed=2).positions[:, 1]
    row = fused["frame"].index(250)
    # Person 2 seen by both sensors, averaged by the filter: near the truth, centimetres.
    assert (
        np.linalg.norm(np.array(fused["Points3D:positions"][row]) - person2[250], axis=1).max()
        < 0.05
    )
    assert f"/world/a/body_{other}/skeleton" in columns and "/world/fused/skeleton" in columns
