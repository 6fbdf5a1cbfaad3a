"""Curation's bookkeeping: recordings named so no two items collide, finished rows on disk
within a second."""

from __future__ import annotations

from pathlib import Path

import pytest

from kinlog.curate import store
from kinlog.curate.items import FILE, SESSION, Item


def test_recording_names_never_collide(tmp_path: Path) -> None:
    paths = ["x/y", "x__y", "x%2Fy", "a/b/c", "a__b/c", "."]
    names = {Item(SESSION, tmp_path / p, p).rrd_name for p in paths}
    assert len(names) == len(paths)
    assert Item(FILE, tmp_path / "x", "x/y").rrd_name == "x%2Fy.rrd"


def test_a_finished_item_is_flushed_within_a_second(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    clock = [100.0]
    monkeypatch.setattr(store.time, "monotonic", lambda: clock[0])
    writer = store.PartWriter(tmp_path / "parts")
    row = {name: None for name in store.REPORT_SCHEMA.names}
    row.update(item_id="a", path="a", kind="file", flags=[])
    clock[0] += 5.0  # long after the writer started: the first item must still wait its second
    writer.add([dict(row)])
    assert not writer.tables  # buffered
    clock[0] += store.FLUSH_S / 2
    writer.flush_if_due()
    assert not writer.tables
    clock[0] += store.FLUSH_S / 2
    writer.flush_if_due()  # what the run calls while no other item finishes
    assert len(writer.tables) == 1 and len(list((tmp_path / "parts").glob("*.parquet"))) == 1
