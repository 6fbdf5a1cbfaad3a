"""Association's memory is flat in session length: rows read a chunk at a time, tracks that
point at their rows instead of copying them, medians that need not hold their distances; and
none of that changes a label (chunk sizes are free to choose)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from kinlog.session import association
from kinlog.session.association import SensorRows, associate


def walker_rows(minutes: float, losses: bool, seed: int = 0) -> list[SensorRows]:
    """Five calibrated sensors watching one walker at 30 Hz with 2 cm noise; with ``losses``
    each loses them about once a minute (a new body id each time), else one id throughout."""
    rng = np.random.default_rng(seed)
    frames = int(30 * 60 * minutes)
    t = np.arange(frames) / 30
    walk = np.stack([1.5 * np.sin(t / 7), 0.9 + 0.05 * np.sin(t), 2 * np.cos(t / 11)], axis=1)
    out = []
    for s in range(5):
        lost = np.zeros(frames, dtype=bool)
        if losses:
            for start in rng.integers(0, frames, max(1, int(minutes))):
                lost[start : start + rng.integers(15, 60)] = True
        keep = np.flatnonzero(~lost)
        ids = np.cumsum(np.r_[0, np.diff(keep) > 1])[: len(keep)] + 1000 * s
        torso = walk[keep] + rng.normal(0, 0.02, (len(keep), 3))
        out.append(SensorRows(f"k{s}", keep, ids, torso))
    return out


def beyond_labels_mb(rows: list[SensorRows]) -> float:
    """tracemalloc's peak during ``associate`` less the labels it returns (MB); the rows
    themselves are the caller's, allocated before."""
    tracemalloc.start()
    try:
        result = associate(rows, 1 / 30)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    n_rows = sum(len(r.frame) for r in rows)
    assert all(label.dtype == np.int32 for label in result.labels)
    assert sum(label.nbytes for label in result.labels) == 4 * n_rows
    return (peak - 4 * n_rows) / 2**20


@pytest.mark.parametrize("losses", [False, True])
def test_memory_beyond_the_labels_is_flat_in_session_length(losses: bool) -> None:
    associate(walker_rows(1, losses), 1 / 30)  # numpy's first-call allocations, not counted
    short = beyond_labels_mb(walker_rows(12, losses))
    long = beyond_labels_mb(walker_rows(48, losses))
    # Per-row copies (the tracks' torso, whole-cluster concatenations, int64 labels) took
    # about 36 MB at 48 minutes: 80 bytes a row. What remains is a few windows of rows,
    # the median's counts and about 1 kB per track (48 more tracks a sensor with losses).
    assert long < 6.0, long
    assert long < short + 1.5, (short, long)


def messy_rows(rng: np.random.Generator) -> list[SensorRows]:
    """Two people and everything the readers give: a second person interleaved row by row,
    duplicated rows, a duplicate under its own body id, untracked torsos, rows out of order,
    a sensor in a frame of its own (uncalibrated)."""
    n = 900
    t = np.arange(n) / 30
    one = np.stack([np.sin(t), np.ones(n), 2 + np.cos(t)], axis=1)
    two = one + np.array([1.5, 0.0, 0.5])
    sensors = []
    for s in range(4):
        keep = np.flatnonzero(~((np.arange(n) > 300 + 50 * s) & (np.arange(n) < 340 + 50 * s)))
        ids = np.where(keep < 300 + 50 * s, 10 * s, 10 * s + 1)
        frames, body = np.r_[keep, np.arange(100, 600)], np.r_[ids, np.full(500, 10 * s + 5)]
        torso = np.r_[one[keep], two[100:600]] + rng.normal(0, 0.01, (len(keep) + 500, 3))
        order = np.argsort(frames, kind="stable")
        frames, body, torso = frames[order], body[order], torso[order]
        dup = rng.integers(0, len(frames), 8)
        frames, body = np.insert(frames, dup, frames[dup]), np.insert(body, dup, body[dup])
        torso = np.insert(torso, dup, torso[dup], axis=0)
        torso[rng.random(len(torso)) < 0.05] = np.nan
        if s == 1:  # a duplicate of some rows under a body id of its own
            again = np.flatnonzero(body == 10)[:40]
            frames, body = np.r_[frames, frames[again]], np.r_[body, np.full(40, 99)]
            torso = np.r_[torso, torso[again]]
        if s == 2:  # two rows swapped: that body id's rows go back in time
            i = np.flatnonzero(body == 20)[50]
            frames[[i, i + 3]] = frames[[i + 3, i]]
        sensors.append(SensorRows(f"k{s}", frames, body, torso, 0 if s < 3 else 4))
    return sensors


def test_labels_do_not_depend_on_the_chunk_size(monkeypatch: pytest.MonkeyPatch) -> None:
    rows = messy_rows(np.random.default_rng(4))
    whole = associate(rows, 1 / 30)
    # Hand-checkable: the walker is body 0 on every calibrated sensor, whatever its ids, and
    # the second person one other body; the uncalibrated sensor numbers its own bodies.
    for s in range(3):
        labels, body = whole.labels[s], rows[s].body
        walker = (body % 10 < 2) | (body == 99)
        assert (labels[walker] == 0).all() and len(np.unique(labels[~walker])) == 1
        assert (labels[~walker] != 0).all()
    monkeypatch.setattr(association, "CHUNK", 64)  # rows, windows: 20 to a sensor
    monkeypatch.setattr(association, "HELD", 50)  # most medians found by counting
    chunked = associate(rows, 1 / 30)
    assert chunked.observations == whole.observations
    for a, b in zip(whole.labels, chunked.labels, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("held", [3, 40, 1000])
def test_a_median_held_or_counted_is_numpys(monkeypatch: pytest.MonkeyPatch, held: int) -> None:
    monkeypatch.setattr(association, "HELD", held)
    rng = np.random.default_rng(held)
    cases = [
        np.abs(rng.normal(0, 1, 2001)),
        np.abs(rng.normal(0, 1, 2000)),
        np.full(999, 0.25),  # every value alike: no bits tell them apart
        np.round(np.abs(rng.normal(0, 0.1, 1500)), 3),  # many ties
        np.r_[np.zeros(600), 10.0 ** rng.uniform(-310, 5, 601)],  # zeros and subnormals
    ]
    for values in cases:
        step = int(rng.integers(1, 300))

        def chunks(values: np.ndarray = values, step: int = step):
            return (values[i : i + step] for i in range(0, len(values), step))

        n, median = association._median(chunks)
        assert n == len(values) and median == np.median(values), (held, len(values))
    assert association._median(lambda: iter([])) == (0, np.inf)
