"""Azure Kinect CSV: the real dual-device set, orientation merge, separators, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from converters.azure_csv import AzureCsvReader
from converters.errors import ConversionError
from converters.schema import orientations_array, positions_array, tracking_array
from converters.skeletons import AZURE_KINECT
from kinlog.simulate.samples import wave_motion, write_azure_csv


def read(path: Path, **kw) -> tuple[pa.Table, AzureCsvReader]:
    with AzureCsvReader(path, **kw) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    return table, reader


def rows_of(path: Path) -> tuple[list[str], list[list[str]]]:
    lines = path.read_text().splitlines()
    return lines[0].split(";"), [ln.split(";") for ln in lines[1:] if ln]


@pytest.mark.parametrize("device", ["master", "sub"])
def test_real_positions_and_orientations(shared_data: Path, device: str) -> None:
    folder = shared_data / "azure-dual"
    pos_path = folder / f"set01_{device}_positions_3d.csv"
    ori_path = folder / f"set01_{device}_orientations_3d.csv"
    header, rows = rows_of(pos_path)
    o_header, o_rows = rows_of(ori_path)
    table, reader = read(pos_path, orientations=ori_path, batch_rows=100)
    assert table.num_rows == len(rows)
    orient_by_key = {(r[0], r[1]): r for r in o_rows}
    unmatched = len({(r[0], r[1]) for r in o_rows} - {(r[0], r[1]) for r in rows})
    assert reader.report.dropped.get("orientation row with no position row", 0) == unmatched
    knee = header.index("KNEE_LEFT (x)")
    knee_j = AZURE_KINECT.index("KNEE_LEFT")
    for i in (0, 400, len(rows) - 1):
        r = rows[i]
        assert table["device_timestamp_ns"][i].as_py() == int(r[0]) * 1000
        assert table["body_id"][i].as_py() == int(r[1])
        mm = [float(v) for v in r[knee : knee + 3]]
        np.testing.assert_allclose(positions_array(table)[i, knee_j], np.array(mm) / 1000,
                                   rtol=1e-6)  # fmt: skip
        level = int(r[knee - 1])
        assert tracking_array(table)[i, knee_j] == [0, 1, 2, 2][level]
        o = orient_by_key[(r[0], r[1])]
        w = o_header.index("KNEE_LEFT (w)")
        np.testing.assert_allclose(orientations_array(table)[i, knee_j],
                                   [float(v) for v in o[w : w + 4]], rtol=1e-6)  # fmt: skip


def test_navel_spelling_and_comma_separator(tmp_path: Path) -> None:
    motion = wave_motion(12, n_bodies=2)
    semi = tmp_path / "semi.csv"
    write_azure_csv(semi, motion)
    comma = tmp_path / "comma.csv"
    comma.write_text(semi.read_text().replace(";", ",").replace("SPINE_NAVEL", "SPINE_NAVAL"))
    a, _ = read(semi)
    b, _ = read(comma)
    assert a.select(["positions", "tracking_state", "body_id"]).equals(
        b.select(["positions", "tracking_state", "body_id"])
    )
    # Two bodies per timestamp share a frame; k4abt x, y are the Kinect v2 ones negated.
    assert a["frame"].to_pylist()[:4] == [0, 0, 1, 1]
    pelvis = positions_array(a)[0, AZURE_KINECT.index("PELVIS")]
    np.testing.assert_allclose(pelvis, motion.positions[0, 0, 0] * [-1, -1, 1], atol=2e-6)


def test_columns_found_by_name_in_any_order(tmp_path: Path) -> None:
    path = tmp_path / "a.csv"
    write_azure_csv(path, wave_motion(5))
    lines = [ln.split(";") for ln in path.read_text().splitlines()]
    order = [1, 0, *reversed(range(2, len(lines[0])))]
    shuffled = tmp_path / "b.csv"
    shuffled.write_text("\n".join(";".join(ln[i] for i in order) for ln in lines) + "\n")
    assert (
        read(path)[0]
        .select(["positions", "timestamp_ns"])
        .equals(read(shuffled)[0].select(["positions", "timestamp_ns"]))
    )


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda ls: [ls[0].replace("KNEE_LEFT (z);", ""), *ls[1:]], "line 1: header lacks"),
        (lambda ls: [*ls[:2], ls[2].replace(";3;", ";5;", 1), *ls[3:]], "line 3: confidence"),
        (lambda ls: [*ls[:3], ls[3][:50]], "line 4: expected 130 fields"),
    ],
)
def test_bad_input(tmp_path: Path, edit, words: str) -> None:
    path = tmp_path / "bad.csv"
    write_azure_csv(path, wave_motion(5))
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    with pytest.raises(ConversionError, match=words):
        read(path)


def test_out_of_order_needs_sorting_only_when_merging(tmp_path: Path) -> None:
    path = tmp_path / "a.csv"
    write_azure_csv(path, wave_motion(6), frames=[0, 2, 1, 3, 4, 5])
    table, _ = read(path)  # kept in file order: sync sorts and reports
    ts = table["device_timestamp_ns"].to_pylist()
    assert ts[1] > ts[2]
    quats = tmp_path / "q.csv"  # the same rows read as an orientation export
    quats.write_text(path.read_text().replace("(c)", "(w)"))
    with pytest.raises(ConversionError, match="line 4: timestamp goes backwards"):
        read(path, orientations=quats)


@pytest.mark.parametrize("device", ["master", "sub"])
def test_pyarrow_fast_path_equals_the_line_path(
    shared_data: Path, monkeypatch: pytest.MonkeyPatch, device: str
) -> None:
    """The fast path (pyarrow's CSV reader) reads the real files whole, orientations
    merged, and gives the table and report the line-by-line path gives."""
    folder = shared_data / "azure-dual"
    pos, ori = (folder / f"set01_{device}_{k}_3d.csv" for k in ("positions", "orientations"))
    with AzureCsvReader(pos, orientations=ori, batch_rows=50) as reader:
        fast = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        assert reader._fast_complete
        fast_report = reader.report.to_dict()
    monkeypatch.setattr(AzureCsvReader, "ends_with_newline", lambda self: False)
    monkeypatch.setattr("converters.azure_csv._OrientationRows.ends_with_newline",
                        lambda self: False)  # fmt: skip
    with AzureCsvReader(pos, orientations=ori, batch_rows=50) as reader:
        slow = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        assert not reader._fast_complete
        assert reader.report.to_dict() == fast_report
    assert fast.equals(slow)


def test_fast_path_hands_over_at_a_blank_line(tmp_path: Path) -> None:
    """A blank line sends the block to the line path, so a later error names its line."""
    from converters.skeletons import AZURE_KINECT

    cols = ["timestamp", "body_idx"] + [f"{j} ({s})" for j in AZURE_KINECT.joints for s in "cxyz"]
    row = ";".join(["1000", "0"] + ["2;1.0;2.0;3.0"] * 32) + "\n"
    bad = row.replace("2;1.0", "9;1.0", 1).replace("1000", "2000", 1)
    path = tmp_path / "a.csv"
    path.write_text(";".join(cols) + "\n" + row + "\n" + bad)
    with pytest.raises(ConversionError, match="line 4: "):
        read(path)
