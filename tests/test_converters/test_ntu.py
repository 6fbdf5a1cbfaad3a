"""NTU RGB+D .skeleton reader: real dumps, generated edge cases, and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from converters.errors import ConversionError
from converters.ntu import NtuReader
from converters.schema import orientations_array, positions_array, tracking_array
from kinlog.simulate.samples import wave_motion, write_ntu


def read(path: Path, **kw) -> tuple[pa.Table, NtuReader]:
    with NtuReader(path, **kw) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    return table, reader


def body_counts(path: Path) -> tuple[int, list[int]]:
    """Walk the file's structure independently of the reader: frame count, bodies per frame."""
    lines = path.read_text().splitlines()
    n_frames, i, counts = int(lines[0]), 1, []
    for _ in range(n_frames):
        n = int(lines[i])
        counts.append(n)
        i += 1 + n * 27  # info line, joint count line, 25 joints per body
    return n_frames, counts


@pytest.mark.parametrize(
    "name",
    ["S001C001P001R001A001.skeleton", "S001C001P001R001A011.skeleton",
     "S002C001P003R001A003.skeleton"],
)  # fmt: skip
def test_real_dump_counts_and_values(shared_data: Path, name: str) -> None:
    path = shared_data / "ntu" / name
    table, reader = read(path)
    n_frames, counts = body_counts(path)
    assert reader.report.records == n_frames
    assert table.num_rows == sum(counts)
    assert reader.report.dropped["frame with no body"] == counts.count(0)
    # Line 5 is the first joint of the first body: check every field against the text.
    lines = path.read_text().splitlines()
    body_id = int(lines[2].split()[0])
    first = [float(v) for v in lines[4].split()]
    last = [float(v) for v in lines[4 + 24].split()]
    pos = positions_array(table)
    np.testing.assert_allclose(pos[0, 0], first[0:3], rtol=1e-6)
    np.testing.assert_allclose(pos[0, 24], last[0:3], rtol=1e-6)
    np.testing.assert_allclose(orientations_array(table)[0, 0], first[7:11], rtol=1e-6)
    assert tracking_array(table)[0, 0] == int(first[11])
    row0 = table.slice(0, 1).to_pylist()[0]
    assert row0["body_id"] == body_id  # 64-bit id, beyond float64's exact range
    np.testing.assert_allclose(row0["extra"]["depth_xy"][0], first[3:5], rtol=1e-6)
    np.testing.assert_allclose(row0["extra"]["color_xy"][0], first[5:7], rtol=1e-6)
    lean = [float(v) for v in lines[2].split()[7:9]]
    np.testing.assert_allclose(row0["extra"]["lean"], lean, rtol=1e-6)
    # 30 Hz, no clock in the file: frame k at k/30 s, and timestamp_ns equals the device clock.
    frames = table["frame"].to_numpy()
    np.testing.assert_array_equal(table["device_timestamp_ns"].to_numpy(),
                                  frames * 1_000_000_000 // 30)  # fmt: skip
    np.testing.assert_array_equal(table["timestamp_ns"], table["device_timestamp_ns"])


def test_crlf_and_lf_read_the_same(tmp_path: Path) -> None:
    motion = wave_motion(20, n_bodies=2, seed=3)
    lf = tmp_path / "lf.skeleton"
    write_ntu(lf, motion)
    crlf = tmp_path / "crlf.skeleton"
    crlf.write_bytes(lf.read_bytes().replace(b"\n", b"\r\n"))
    a, _ = read(lf)
    b, _ = read(crlf)
    assert a.select(["frame", "body_id", "positions"]).equals(
        b.select(["frame", "body_id", "positions"])
    )


def test_round_trip_of_generated_bodies(tmp_path: Path) -> None:
    """Several bodies, frames with one body missing, small batches: values as written."""
    motion = wave_motion(40, n_bodies=3, seed=1)
    path = tmp_path / "multi.skeleton"
    ids = [11, 22, 33]
    write_ntu(path, motion, body_ids=ids)
    table, reader = read(path, batch_rows=7)
    frames, bodies = np.nonzero(motion.present)
    assert table.num_rows == len(frames)
    np.testing.assert_array_equal(table["frame"].to_numpy(), frames)
    np.testing.assert_array_equal(table["body_id"].to_numpy(), np.array(ids)[bodies])
    # %.7g text: 7 significant digits survive, float32 keeps them.
    np.testing.assert_allclose(positions_array(table), motion.positions[frames, bodies],
                               rtol=1e-6, atol=1e-7)  # fmt: skip
    np.testing.assert_array_equal(tracking_array(table), motion.tracking_state[frames, bodies])
    assert reader.report.rows == len(frames)


def test_zero_body_frames_are_counted(tmp_path: Path) -> None:
    path = tmp_path / "empty.skeleton"
    path.write_text("3\n0\n0\n0\n")
    table, reader = read(path)
    assert table.num_rows == 0
    assert reader.report.records == 3
    assert reader.report.dropped["frame with no body"] == 3


def _broken(tmp_path: Path, edit) -> Path:
    motion = wave_motion(5, seed=2)
    path = tmp_path / "bad.skeleton"
    write_ntu(path, motion)
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(edit(lines)))
    return path


@pytest.mark.parametrize(
    ("edit", "line", "words"),
    [
        (lambda ls: ls[:40], 41, "truncated"),  # cut inside the second frame's joints
        (lambda ls: [*ls[:10], "0.1 0.2 zz 1 1 1 1 1 0 0 0 2\n", *ls[11:]], 11, "'zz'"),
        (lambda ls: [*ls[:10], "0.1 0.2 0.3\n", *ls[11:]], 11, "expected 12 fields"),
        (lambda ls: [*ls[:3], "24\n", *ls[4:]], 4, "joint count 24"),
        (lambda ls: ["x\n", *ls[1:]], 1, "frame count"),
        (lambda ls: [*ls, "1\n"], 142, "data after the last"),  # 1 + 5 frames x 28 lines
        (lambda ls: [*ls[:10], ls[10].rsplit(" ", 1)[0] + " 7\n", *ls[11:]], 11, "tracking"),
    ],
)
def test_bad_input_names_file_and_line(tmp_path: Path, edit, line: int, words: str) -> None:
    path = _broken(tmp_path, edit)
    with pytest.raises(ConversionError) as err:
        read(path)
    message = str(err.value)
    assert str(path) in message
    assert f"line {line}:" in message
    assert words in message


@pytest.mark.parametrize(
    "name",
    ["S001C001P001R001A001.skeleton", "S001C001P001R001A011.skeleton",
     "S002C001P003R001A003.skeleton"],
)  # fmt: skip
def test_pyarrow_fast_path_equals_the_line_path(
    shared_data: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    """The fast path (Arrow string kernels) reads the real files whole, LF and CRLF, and
    gives the table and report the line-by-line path gives."""
    path = shared_data / "ntu" / name
    with NtuReader(path, batch_rows=7) as reader:
        fast = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        assert reader._fast_complete
        fast_report = reader.report.to_dict()
    monkeypatch.setattr(NtuReader, "ends_with_newline", lambda self: False)
    with NtuReader(path, batch_rows=7) as reader:
        slow = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        assert not reader._fast_complete
        assert reader.report.to_dict() == fast_report
    assert fast.equals(slow)
