"""The array-native session pipeline: `Session.run`'s blocks equal every method stepped frame
by frame (the smoother's estimate replaced per frame), whatever the block size; the per-frame
views equal the arrays; `RowQueue` regroups blocks into exact chunks; `ahead` makes them in a
thread of its own, in order, never more than its depth ahead; the fast paths
(`finite_xyz`, a one-to-one joint map, the size report from the footer) say what the slow
ones say."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
import tomli_w

from fusion import BlockResult, SmoothingMethod, StepResult
from kinlog.errors import KinlogError
from kinlog.record.recorder import RecordOptions, record_session, size_report
from kinlog.session.blocks import RowQueue, ahead, finite_xyz
from kinlog.session.directory import create_session, open_session
from kinlog.session.markers import apply_weights
from kinlog.simulate.samples import wave_motion, write_kinect_csv

N = 90
METHODS = ("default", "average", "smoothed")


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three Kinects of one motion: k1 calibrated (given), k2 not (an identity nobody gave:
    left out of fusion though its rows are on the grid), k1 losing frames 30-44."""
    tmp = tmp_path_factory.mktemp("blocks")
    for i in range(3):
        frames = [k for k in range(N) if i != 1 or not 30 <= k < 45]
        write_kinect_csv(tmp / f"k{i}.csv", wave_motion(N, seed=5, noise_seed=i), frames=frames)
    (tmp / "cal.toml").write_text(tomli_w.dumps({"k1": np.eye(4).tolist()}))
    create_session(tmp / "s", [(f"k{i}", tmp / f"k{i}.csv") for i in range(3)],
                   calibration=tmp / "cal.toml")  # fmt: skip
    return tmp / "s"


def stepped(session_dir: Path, method: str) -> list[StepResult]:
    """``method`` fed the session's calibrated observations one frame at a time with
    ``step``; for a smoothing method, the forward results with the smoothed estimate put in
    frame by frame (`SmoothedTrack.replace_estimate`): the pipeline as it was per frame."""
    session = open_session(session_dir)
    step = session.method(method)
    results = [step.step(g) for g in session.frames(calibrated_only=True)]
    if isinstance(step, SmoothingMethod):
        track = step.finish()
        results = [track.replace_estimate(k, r) for k, r in enumerate(results)]
    return results


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


@pytest.mark.parametrize("chunk", [7, 1024])
def test_run_equals_every_method_stepped_frame_by_frame(session_dir: Path, chunk: int) -> None:
    session = open_session(session_dir)
    assert session.calibration_state()["k2"] == "uncalibrated"
    blocks = list(session.run(METHODS, chunk=chunk))
    assert [b.start for b in blocks] == list(range(0, N, chunk))
    for method in METHODS:
        expected = stepped(session_dir, method)
        assert len(expected) == N
        for name in BlockResult._fields:
            got = np.concatenate([getattr(b.arrays[method], name) for b in blocks])
            want = np.stack([np.asarray(getattr(r, name)) for r in expected])
            assert same(got, want.astype(got.dtype)), f"{method}.{name}"
        # the per-frame view of the arrays is the stepped result, field for field
        views = [r for b in blocks for r in b.results[method]]
        for view, want in zip(views, expected, strict=True):
            assert view.t_ns == want.t_ns and view.dt_s == want.dt_s
            assert same(view.position, want.position) and same(view.noise, want.noise)
    smoothed = np.concatenate([b.arrays["smoothed"].position for b in blocks])
    forward = np.concatenate([b.arrays["default"].position for b in blocks])
    assert not same(smoothed, forward)  # the smoothed estimate, not the forward one
    # The observations are as observed: k2 is valid on the grid, but fusion never saw it.
    valid = np.concatenate([b.observations.valid for b in blocks])
    assert valid[:, 2].any()
    noise = np.concatenate([b.arrays["default"].noise for b in blocks])
    assert np.isnan(noise[:, 2]).all() and np.isfinite(noise[:, 0]).any()
    groups = [g for b in blocks for g in b.groups]
    for k, group in enumerate(open_session(session_dir).frames()):
        assert group.t_ns == groups[k].t_ns and same(group.positions, groups[k].positions)
        assert same(group.valid, groups[k].valid)
    # k1's lost stretch: no valid entry of it there, in the arrays as in the groups
    assert not valid[30:45, 1].any() and valid[:30, 1].any()


def test_row_queue_gives_exact_chunks_in_order() -> None:
    rows = np.arange(15)
    queue = RowQueue()
    start = 0
    for size in (5, 0, 7, 3):
        queue.put({"a": rows[start : start + size], "b": 2 * rows[start : start + size]})
        start += size
    chunks = [queue.take(4) for _ in range(3)]
    assert [len(c["a"]) for c in chunks] == [4, 4, 4] and len(queue) == 3
    rest = queue.take()
    assert len(queue) == 0 and queue.take() == {}
    a = np.concatenate([c["a"] for c in [*chunks, rest]])
    b = np.concatenate([c["b"] for c in [*chunks, rest]])
    assert (a == rows).all() and (b == 2 * rows).all()
    with pytest.raises(ValueError, match="disagree in rows"):
        queue.put({"a": rows[:3], "b": rows[:2]})


def test_finite_xyz_is_isfinite_all() -> None:
    points = np.random.default_rng(0).normal(size=(40, 5, 25, 3))
    points[points > 1.5] = np.nan
    points[points < -2.0] = np.inf
    assert (finite_xyz(points) == np.isfinite(points).all(-1)).all()


def test_a_one_to_one_joint_map_is_the_point_itself() -> None:
    """A map whose joints are single points (a selection, weight 1) gives those points, NaN
    where one is missing or not finite or the joint is unmapped: the weighted mean's result,
    computed here from its definition; a map with a mean of two points is the mean."""
    rng = np.random.default_rng(1)
    points = rng.normal(size=(30, 6, 3))
    points[3, 2] = np.nan
    points[4, 0, 1] = np.inf
    select = np.zeros((4, 6))
    select[0, 2], select[1, 0], select[3, 5] = 1.0, 1.0, 1.0  # joint 2 unmapped
    want = np.einsum("fm,nmc->nfc", select, np.nan_to_num(points))
    missing = np.einsum("fm,nm->nf", select > 0, ~np.isfinite(points).all(-1)) > 0
    want[missing | ~(select > 0).any(axis=1)] = np.nan
    got = apply_weights(select, points)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.isnan(got[3, 0]).all() and np.isnan(got[4, 1]).all() and np.isnan(got[:, 2]).all()
    mean = np.zeros((1, 6))
    mean[0, 1] = mean[0, 4] = 0.5
    np.testing.assert_allclose(apply_weights(mean, points)[:, 0],
                               (points[:, 1] + points[:, 4]) / 2)  # fmt: skip


def test_size_report_reads_the_footer_and_falls_back_to_the_chunks(
    session_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The footer's manifest and decoding every chunk name the same families; the footer's
    uncompressed IPC bytes are the chunks' Arrow bytes plus each chunk's framing (its schema
    and metadata: a few kB, which dominates a family of tiny chunks)."""
    out = tmp_path / "s.rrd"
    summary = record_session(open_session(session_dir), out, RecordOptions())
    footer = size_report(out)
    assert summary.sizes == footer

    def no_footer(self: rrc.RrdReader, **_: object) -> None:
        raise ValueError("no footer")

    chunks: dict[str, int] = {}
    for chunk in rrc.RrdReader(out).stream():
        family = "/".join(chunk.entity_path.strip("/").split("/")[:2]) or "/"
        chunks[family] = chunks.get(family, 0) + 1
    monkeypatch.setattr(rrc.RrdReader, "store", no_footer)
    decoded = size_report(out)
    assert set(decoded) == set(footer) == set(chunks)
    for family, size in decoded.items():
        assert size < footer[family] <= 1.1 * size + 8192 * chunks[family], family


def test_ahead_gives_every_item_in_order_the_first_from_the_callers_thread() -> None:
    threads: list[int] = []

    def items() -> Iterator[int]:
        for i in range(50):
            threads.append(threading.get_ident())
            yield i

    assert list(ahead(items())) == list(range(50))
    assert threads[0] == threading.get_ident()  # start-up checks and warnings reach the caller
    assert set(threads[1:]) and threading.get_ident() not in threads[1:]


@pytest.mark.parametrize("depth", [1, 2])
def test_ahead_makes_at_most_depth_items_ahead_of_the_one_held(depth: int) -> None:
    made = [0]

    def items() -> Iterator[int]:
        for i in range(20):
            made[0] += 1
            yield i

    for held, item in enumerate(ahead(items(), depth)):
        time.sleep(0.01)  # time for the producer to run as far ahead as it may
        assert item == held
        assert made[0] <= held + 1 + depth


def test_ahead_raises_the_producers_error_at_its_item_and_stops_when_left() -> None:
    def failing() -> Iterator[int]:
        yield 0
        yield 1
        raise KinlogError("bad record 2")

    seen = []
    with pytest.raises(KinlogError, match="bad record 2"):
        for item in ahead(failing()):
            seen.append(item)
    assert seen == [0, 1]

    closed = threading.Event()

    def endless() -> Iterator[int]:
        try:
            yield from itertools.count()
        finally:
            closed.set()

    for item in ahead(endless()):
        if item == 3:
            break
    assert closed.is_set()  # the generator was closed, in its thread, before the loop went on
    assert not [t for t in threading.enumerate() if t.name == "kinlog-ahead"]
