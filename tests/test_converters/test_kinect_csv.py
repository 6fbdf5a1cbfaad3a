"""KinectReader CSV: real files, dropped frames as gaps, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from converters.errors import ConversionError
from converters.kinect_csv import KinectCsvReader
from converters.schema import positions_array, tracking_array
from kinlog.simulate.samples import wave_motion, write_kinect_csv


def read(path: Path, **kw) -> tuple[pa.Table, KinectCsvReader]:
    with KinectCsvReader(path, **kw) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    return table, reader


@pytest.mark.parametrize("name", ["KinectReader_joints.csv", "Ges01_wavehand.csv"])
def test_real_file_counts_and_values(shared_data: Path, name: str) -> None:
    path = shared_data / "kinect-v2-csv" / name
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    table, reader = read(path)
    assert table.num_rows == len(lines) == reader.report.records
    for row in (0, len(lines) // 2, len(lines) - 1):
        fields = lines[row].rstrip(",").split(",")
        assert len(fields) == 101
        assert table["device_timestamp_ns"][row].as_py() == int(fields[0]) * 100
        values = np.array(fields[1:], dtype=float).reshape(25, 4)
        np.testing.assert_allclose(positions_array(table)[row], values[:, :3], rtol=1e-6)
        np.testing.assert_array_equal(tracking_array(table)[row], values[:, 3])
    # One body per line, frames numbered by distinct timestamp.
    assert set(table["body_id"].to_pylist()) == {0}
    assert table["frame"].to_pylist() == list(range(len(lines)))


def test_dropped_frames_stay_gaps(tmp_path: Path) -> None:
    path = tmp_path / "drops.csv"
    write_kinect_csv(path, wave_motion(30), frames=[k for k in range(30) if k not in (10, 11, 20)])
    table, _ = read(path, batch_rows=4)
    ticks = table["device_timestamp_ns"].to_numpy() // 100
    steps = np.diff(ticks)
    period = round(1e7 / 30)
    assert sorted(set(steps.tolist())) == [period, 2 * period, 3 * period]
    assert table.num_rows == 27


def test_two_bodies_at_one_instant_get_two_ids(tmp_path: Path) -> None:
    path = tmp_path / "two.csv"
    write_kinect_csv(path, wave_motion(6))
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(line for line in lines for _ in range(2)))  # every row twice
    table, _ = read(path, batch_rows=3)  # batches split a frame's two rows
    assert table["frame"].to_pylist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert table["body_id"].to_pylist() == [0, 1] * 6


@pytest.mark.parametrize(
    ("text", "line", "words"),
    [
        ("123,1,2,3,2,\n", 1, "expected 101 fields"),
        ("123" + ",0.1,0.2,0.3,2" * 24 + ",0.1 0.2,0.3,2,\n", 1, "expected 101 fields, found 100"),
        ("x" + ",0.1,0.2,0.3,2" * 25 + ",\n", 1, "field 1"),
        ("1.5" + ",0.1,0.2,0.3,2" * 25 + ",\n", 1, "not an integer"),
        ("100" + ",0.1,0.2,0.3,2" * 25 + ",\n\n" + "200" + ",0.1,0.2,0.3,9" * 25 + ",\n", 3,
         "tracking state 9"),
    ],
)  # fmt: skip
def test_bad_input_names_line(tmp_path: Path, text: str, line: int, words: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ConversionError, match=f"line {line}: .*{words}"):
        read(path)


@pytest.mark.parametrize("name", ["KinectReader_joints.csv", "Ges01_wavehand.csv"])
def test_pyarrow_fast_path_equals_the_line_path(
    shared_data: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    """The fast path (pyarrow's CSV reader) reads the real files whole, and gives the
    table the line-by-line path gives."""
    path = shared_data / "kinect-v2-csv" / name
    with KinectCsvReader(path, batch_rows=100) as reader:
        fast = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        assert reader._fast_complete
        fast_report = reader.report.to_dict()
    monkeypatch.setattr(KinectCsvReader, "ends_with_newline", lambda self: False)
    with KinectCsvReader(path, batch_rows=100) as reader:
        slow = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        assert not reader._fast_complete
        assert reader.report.to_dict() == fast_report
    assert fast.equals(slow)


def test_fast_path_hands_over_at_the_bad_block(tmp_path: Path) -> None:
    """Rows before a bad one convert; the error names the bad row's line, blank lines
    counted, as the line path does."""
    good = "100" + ",0.1,0.2,0.3,2" * 25 + ",\n"
    path = tmp_path / "late.csv"
    path.write_text(good * 3 + "\n" + good.replace(",2,", ",nan,", 1))
    with pytest.raises(ConversionError, match="line 5: "):
        read(path)
