"""Curation flags per source kind and rate, and a report that tells items apart (no Dask)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from kinlog.curate.items import FILE, SESSION, Item
from kinlog.curate.metrics import RULES, companion_of
from kinlog.curate.report import companions, summary_markdown, worst_table
from kinlog.curate.run import source_row
from kinlog.session.directory import open_session
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.writer import simulate_session

JITTERY = next(r for r in RULES if r.flag == "jittery")


@pytest.mark.parametrize(
    ("row", "flagged"),
    [
        ({"jitter_ms2": 60.0, "rate_hz": 30.0, "role": "kinect"}, True),
        ({"jitter_ms2": 40.0, "rate_hz": 30.0, "role": "kinect"}, False),
        # a Kinect stream at 15 Hz: the bar is a quarter (12.5 m/s^2)
        ({"jitter_ms2": 20.0, "rate_hz": 15.0, "format": "kinect_v2_csv"}, True),
        # clean 120 Hz mocap: 16 x the 30 Hz noise for the same sigma, bar 20 x 16 = 320
        ({"jitter_ms2": 200.0, "rate_hz": 120.0, "role": "mocap"}, False),
        ({"jitter_ms2": 400.0, "rate_hz": 120.0, "role": "mocap"}, True),
        ({"jitter_ms2": 30.0, "rate_hz": 30.0, "format": "motive_csv"}, True),  # mocap bar 20
        ({"jitter_ms2": 30.0, "rate_hz": None, "role": "kinect"}, False),  # unknown rate: 50
    ],
)
def test_jitter_bar_depends_on_kind_and_rate(row: dict[str, Any], flagged: bool) -> None:
    assert JITTERY.applies(row) is flagged


def test_a_simulated_120_hz_mocap_is_not_jittery(tmp_path: Path) -> None:
    """The simulated session's mocap (120 Hz, sub-mm noise) measures far more than 50
    m/s^2 by the 30 Hz Kinect bar, and is not flagged by its own."""
    simulate_session(tmp_path / "s", builtin_motion("kick", 4.0, 0), seed=0)
    session = open_session(tmp_path / "s")
    spec = session.manifest.mocap[0]
    row = source_row(Item(SESSION, tmp_path / "s", "s"), session, spec)
    assert row["rate_hz"] == pytest.approx(120, rel=0.01)
    flags = [r.flag for r in RULES if r.applies(row)]
    assert "jittery" not in flags, (row["jitter_ms2"], flags)
    kinect = source_row(Item(SESSION, tmp_path / "s", "s"), session, session.manifest.kinects[0])
    assert "jittery" not in [r.flag for r in RULES if r.applies(kinect)]


def _row(path: str, **values: Any) -> dict[str, Any]:
    row = {"item_id": path, "path": path, "kind": FILE, "flags": [], "badness": 0.0,
           "error": None, "notes": None, "tracked_share": 0.9, "dropped_frames": 0,
           "rate_hz": 30.0, "jitter_ms2": 5.0, "bone_cv": 0.03, "swap_events": 0,
           "disagreement_m": None, "format": "kinect_v2_csv"}  # fmt: skip
    row.update(values)
    return row


def test_orientation_csvs_are_companions_and_cut_tables_say_so(tmp_path: Path) -> None:
    rows = [_row(f"k{i:02d}.csv", badness=i / 100) for i in range(30)]
    rows.append(_row("a/x_positions_3d.csv", format="azure_kinect_csv"))
    rows.append(_row("a/x_orientations_3d.csv", error="header lacks 32 columns",
                     flags=["error"], badness=10.0))  # fmt: skip
    rows.append(
        _row(
            "b/y_orientations_3d.csv",
            error="header lacks 32 columns",
            flags=["error"],
            badness=10.0,
        )
    )  # fmt: skip (no positions file: an error)
    rows.append(_row("m.csv", format="motive_csv", rate_hz=120.0))
    assert companion_of("a/x_orientations_3d.csv", {r["path"] for r in rows}) == (
        "a/x_positions_3d.csv"
    )
    kept, paired = companions(rows)
    assert paired == {"a/x_orientations_3d.csv": "a/x_positions_3d.csv"}
    assert len(kept) == len(rows) - 1
    text = summary_markdown(rows, tmp_path, [], [], tmp_path)
    assert "| error | 1 |" in text  # only the orphan orientation file
    assert "- 1 companion files" in text
    assert "- 31 Kinect rows and 1 mocap rows measured" in text
    assert "20 of 33 rows shown." in text
    table = worst_table(kept)
    assert table[0] == "20 of 33 rows shown."
    assert any("| `m.csv` | mocap |" in line for line in table) is False  # badness 0: cut
    assert "| `b/y_orientations_3d.csv` |  | 10.00 | error |" in "\n".join(table)
