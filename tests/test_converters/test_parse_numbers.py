"""The numeric text parser every text reader shares (Arrow's string kernels and cast):
the same doubles as Python's ``float`` for every way writers spell a number, whitespace runs
and separators as the formats use them, every line's field count checked, and Motive's empty
cells as NaN."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from converters.base import TextReader, parse_numbers
from converters.errors import ConversionError
from converters.motive_csv import MotiveCsvReader
from converters.schema import NOT_TRACKED, TRACKED, positions_array, tracking_array


def parse(lines: list[str], n_fields: int, sep: str = " ", first_line: int = 10) -> np.ndarray:
    """``parse_numbers`` on ``lines`` as if they were the file's lines ``first_line``..."""
    reader = TextReader(Path("numbers.txt"))
    return parse_numbers(reader, lines, lambda i: first_line + i, n_fields, sep)


def spellings(rng: np.random.Generator, n: int) -> list[str]:
    """``n`` finite doubles spelt the ways exporters write them: shortest repr, fixed
    decimals, 17 significant digits, exponents, a leading '+' or a bare '.5'."""
    half = n // 2
    values = np.concatenate([rng.normal(0, 100, half), 10.0 ** rng.uniform(-300, 300, n - half)])
    rng.shuffle(values)
    styles = [repr, "{:.4f}".format, "{:.17g}".format, "{:.6e}".format, "{:+.3f}".format,
              lambda v: f"{v:.3f}".replace("0.", ".", 1)]  # fmt: skip
    return [styles[i % len(styles)](float(v)) for i, v in enumerate(values)]


def test_values_are_the_doubles_python_float_reads() -> None:
    rng = np.random.default_rng(7)
    tokens = spellings(rng, 6000)
    rows = [tokens[i : i + 12] for i in range(0, len(tokens), 12)]
    expected = np.array([[float(t) for t in row] for row in rows])
    for sep, join in ((" ", " "), (",", ","), (";", ";"), (",", " , ")):
        got = parse([join.join(row) for row in rows], 12, sep)
        assert got.dtype == np.float64 and got.shape == expected.shape
        # Bit for bit: the cast rounds correctly, as float() does.
        assert np.array_equal(got.view(np.int64), expected.view(np.int64)), sep


def test_whitespace_runs_tabs_and_leading_blanks_separate_bvh_fields() -> None:
    lines = ["1 2 3", "  4\t5   6", "\t7 \t 8\t9\t", "10 11 12\n"]
    np.testing.assert_array_equal(parse(lines, 3), np.arange(1, 13).reshape(4, 3))


@pytest.mark.parametrize(
    ("lines", "sep", "message"),
    [
        # A field moved to the next line: the total count is right, the rows are not.
        (["1 2 3", "4 5", "6 7 8 9"], " ", "line 11: expected 3 fields, found 2"),
        # A comma typed as a space: two numbers in one field of a CSV.
        (["1,2,3", "4,5 6"], ",", "line 11: expected 3 fields, found 2"),
        (["1,2,3", "4,,6"], ",", "line 11: field 2 is not a finite number: ''"),
        (["1 2 3", "4 x 6"], " ", "line 11: field 2 is not a finite number: 'x'"),
        (["1 2 3", "4 5 inf"], " ", "line 11: field 3 is not a finite number: 'inf'"),
        (["1 nan 3"], " ", "line 10: field 2 is not a finite number: 'nan'"),
        (["1 2 0x10"], " ", "line 10: field 3 is not a finite number: '0x10'"),
    ],
)
def test_bad_lines_are_named_with_their_field(lines: list[str], sep: str, message: str) -> None:
    with pytest.raises(ConversionError, match=message):
        parse(lines, 3, sep)


def test_no_lines_parse_to_an_empty_block() -> None:
    assert parse([], 5).shape == (0, 5)


MOTIVE = """\
Format Version,1.23,Take Name,t,Export Frame Rate,100,Total Exported Frames,4,\
Rotation Type,Quaternion,Length Units,Meters
,
,Type,Marker,Marker,Marker,Marker,Marker,Marker
,Name,a,a,a,b,b,b
,ID,1,1,1,2,2,2
,,Position,Position,Position,Position,Position,Position
Frame,Time (Seconds),X,Y,Z,X,Y,Z
0,0.00,1.5,2.5,3.5,,,
1,0.01, 4 ,5,6,7,8,9
2,0.02,nan,1e-3,-0.25
3,0.03,,,,.5,-.5,+2
"""


def test_motive_cells_empty_short_rows_and_blanks(tmp_path: Path) -> None:
    path = tmp_path / "m.csv"
    path.write_text(MOTIVE)
    with MotiveCsvReader(path, batch_rows=3) as reader:
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
    positions, states = positions_array(table), tracking_array(table)
    t, n = TRACKED, NOT_TRACKED
    assert states.tolist() == [[t, n], [t, t], [n, n], [n, t]]
    np.testing.assert_array_equal(positions[0, 0], [1.5, 2.5, 3.5])
    np.testing.assert_array_equal(positions[1], [[4, 5, 6], [7, 8, 9]])
    np.testing.assert_array_equal(positions[3, 1], [0.5, -0.5, 2])
    assert table.column("frame").to_pylist() == [0, 1, 2, 3]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace("1,0.01, 4 ,5,6,7,8,9", "1,0.01,4,5,6,7,8,9,10"),
         "line 9: expected 8 fields, found 9"),
        (lambda t: t.replace("1,0.01, 4 ,5", "1,0.01,4 5,5"), "line 9: field 3 is not a number"),
        (lambda t: t.replace("2,0.02,nan", "2,0.02,n/a"), "line 10: field 3 is not a number"),
    ],
)  # fmt: skip
def test_motive_bad_cells_name_line_and_field(tmp_path: Path, edit, message: str) -> None:
    path = tmp_path / "m.csv"
    path.write_text(edit(MOTIVE))
    with pytest.raises(ConversionError, match=message), MotiveCsvReader(path) as reader:
        list(reader.batches())
