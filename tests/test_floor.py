"""The floor estimate: a known tilted floor recovered from skeletons standing on it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from converters.skeletons import AZURE_KINECT, KINECT_V2
from kinlog.session.directory import open_session
from kinlog.session.floor import Floor, floor_from_points
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.writer import simulate_session


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _standing(n: int, up: np.ndarray, floor_point: np.ndarray, rng: np.random.Generator):
    """n frames of a Kinect v2 skeleton: feet on the floor, head 1.7 m above, jitter 1 cm."""
    j = KINECT_V2.n_joints
    local = np.zeros((n, j, 3))
    heights = {"Head": 1.7, "SpineBase": 1.0, "FootLeft": 0.0, "FootRight": 0.0,
               "AnkleLeft": 0.08, "AnkleRight": 0.08}  # fmt: skip
    for name, h in heights.items():
        local[:, KINECT_V2.index(name), 1] = h
    local[:, KINECT_V2.index("FootLeft"), 0] = -0.15
    local[:, KINECT_V2.index("FootRight"), 0] = 0.15
    local += rng.normal(0, 0.01, local.shape)
    local[:, [KINECT_V2.index("FootLeft"), KINECT_V2.index("FootRight")], 1] = np.abs(
        rng.normal(0, 0.01, (n, 2))
    )  # soles never below the floor
    walk = rng.uniform(-1, 1, (n, 1, 3)) * np.array([1.0, 0.0, 1.0])
    local += walk
    rotation = _rotation(np.cross([0.0, 1.0, 0.0], up), np.arccos(up[1] / np.linalg.norm(up)))
    tracked = np.zeros((n, j), dtype=bool)
    tracked[:, [KINECT_V2.index(k) for k in heights]] = True
    return local @ rotation.T + floor_point, tracked


def test_a_tilted_floor_is_recovered() -> None:
    rng = np.random.default_rng(3)
    up = np.array([0.1, 0.97, -0.2])
    up /= np.linalg.norm(up)
    floor_point = np.array([0.3, -1.2, 2.5])
    positions, tracked = _standing(500, up, floor_point, rng)
    floor = floor_from_points(positions, tracked, KINECT_V2)
    assert floor is not None
    assert np.degrees(np.arccos(np.clip(floor.up @ up, -1, 1))) < 1.5
    # the floor plane passes within 2 cm of the true one, under the subject
    assert abs((floor.origin - floor_point) @ up) < 0.02
    heights = floor.height_of(positions[:, KINECT_V2.index("Head")])
    assert abs(np.median(heights) - 1.7) < 0.03


def test_lab_frames_are_rigid_and_put_up_on_y_or_z() -> None:
    up = np.array([0.0, -1.0, 0.0])  # an Azure Kinect's y points down
    floor = Floor(up, np.array([0.0, 1.0, 2.0]))
    for z_up, axis in ((False, 1), (True, 2)):
        transform = floor.to_lab(z_up)
        rotation = transform[:3, :3]
        assert np.allclose(rotation @ rotation.T, np.eye(3))
        assert np.isclose(np.linalg.det(rotation), 1.0)  # right-handed, not mirrored
        head = np.array([0.0, 1.0 - 1.7, 2.0])  # 1.7 m above the floor point
        lab = rotation @ head + transform[:3, 3]
        assert np.isclose(lab[axis], 1.7)
        assert np.allclose(np.delete(lab, axis), 0.0)


def test_no_estimate_without_feet() -> None:
    positions = np.zeros((50, AZURE_KINECT.n_joints, 3))
    tracked = np.zeros((50, AZURE_KINECT.n_joints), dtype=bool)
    assert floor_from_points(positions, tracked, AZURE_KINECT) is None


def test_a_session_floor_from_a_given_plan_is_the_one_it_plans_itself(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """record passes the plan it computed: the floor samples that plan instead of planning
    the session a second time, and comes out the same."""
    simulate_session(tmp_path / "s", builtin_motion("walk_circle", 5, 0), seed=0)
    alone = open_session(tmp_path / "s").floor()
    session = open_session(tmp_path / "s")
    plan = session.plan()
    monkeypatch.setattr(session, "plan", lambda body=None: pytest.fail("planned again"))
    given = session.floor(plan)
    assert alone is not None and given is not None
    assert np.array_equal(alone.up, given.up) and np.array_equal(alone.origin, given.origin)


def test_the_sample_is_gathered_in_pieces_as_it_would_be_at_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The floor's sample is read a piece at a time with the pages handed back after each
    (an even sample of a long session touches every page): the same positions and tracking,
    bit for bit, as one gather, rows without a source row (-1) included, and the pages handed
    back once per piece."""
    import kinlog.session.floor as floor

    simulate_session(tmp_path / "s", builtin_motion("walk_circle", 5, 0), seed=0)
    session = open_session(tmp_path / "s")
    view = session.sensors()[1]
    rows = session.plan().rows[1, ::3].copy()
    rows[[0, 7, 20]] = -1
    released: list[int] = []
    release = session.release_pages
    monkeypatch.setattr(session, "release_pages", lambda: (released.append(1), release())[1])
    monkeypatch.setattr(floor, "SAMPLE_PIECE", 13)
    positions, tracking = floor._sampled(session, view, rows)
    whole_positions, whole_tracking = view.gather(rows)
    assert np.array_equal(positions, whole_positions, equal_nan=True)
    assert np.array_equal(tracking, whole_tracking)
    assert len(released) == -(-len(rows) // 13)
