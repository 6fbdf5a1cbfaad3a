"""Issue #21: bad input never becomes silent wrong data. One regression test per case the
mutation campaign found: silent truncation, absurd values, overflowing timestamps, stray
exception types, misleading messages. Expected values are computed here from the input
(file sizes, the row written), not taken from a conversion."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

from converters.arrow_file import ArrowReader
from converters.base import ConversionReport
from converters.bounds import INVALID_BEYOND, INVALID_NOT_FINITE, check_rate
from converters.errors import ConversionError
from converters.registry import open_reader
from converters.rosbag import load_mapping
from converters.schema import (
    METADATA_KEY,
    NOT_TRACKED,
    TRACKED,
    StreamMeta,
    build_batch,
    make_schema,
    positions_array,
    tracking_array,
)
from converters.skeletons import KINECT_V2

J = KINECT_V2.n_joints


def convert(path: Path, **options: object) -> tuple[pa.Table, ConversionReport]:
    with open_reader(path, **options) as reader:  # type: ignore[arg-type]
        table = pa.Table.from_batches(list(reader.batches()), schema=reader.schema)
        return table, reader.report


def refused(path: Path, *words: str, **options: object) -> str:
    """The one-line ConversionError converting ``path`` raises; it names the file and
    ``words``."""
    with pytest.raises(ConversionError) as info:
        convert(path, **options)
    message = str(info.value)
    assert message.startswith(str(path)) and "\n" not in message, message
    for word in words:
        assert word in message, message
    return message


def kinect_row(ticks: int, value: str = "0.5") -> str:
    """One KinectReader line: 25 joints at (value, 0.25, 2.0), all tracked."""
    joints = ",".join(f"{value if j == 3 else '0.1'},0.25,2.0,2" for j in range(J))
    return f"{ticks},{joints},\n"


def write_kinect(path: Path, rows: list[str]) -> Path:
    path.write_text("".join(rows))
    return path


# --- silent truncation -------------------------------------------------------------------


C3D_DATA_START = (29 - 1) * 512  # Vicon.c3d header word 9: data start block 29
C3D_FRAME_BYTES = (51 * 4 + 38 * 20) * 4  # 51 float points (x y z residual), 38 x 20 analogs


def test_truncated_c3d_is_refused_or_converts_its_complete_frames(
    shared_data: Path, tmp_path: Path
) -> None:
    data = (shared_data / "c3d" / "Vicon.c3d").read_bytes()
    cut = tmp_path / "cut.c3d"
    size = len(data) // 2
    cut.write_bytes(data[:size])
    complete = (size - C3D_DATA_START) // C3D_FRAME_BYTES
    refused(cut, "file ends after", f"{complete} complete frames of the 580", "--allow-truncated")
    table, report = convert(cut, allow_truncated=True)
    assert table.num_rows == complete
    assert report.truncated == 580 - complete
    assert any("truncated" in note for note in report.notes)
    full, _ = convert(shared_data / "c3d" / "Vicon.c3d")
    np.testing.assert_array_equal(positions_array(table), positions_array(full)[:complete])


def test_half_motive_export_is_refused_and_never_keeps_a_partial_row(
    shared_data: Path, tmp_path: Path
) -> None:
    text = (shared_data / "optitrack" / "test_markers_enabled.csv").read_bytes()
    cut = tmp_path / "half.csv"
    cut.write_bytes(text[: len(text) // 2])
    lines = text[: len(text) // 2].split(b"\n")
    header_lines = next(i for i, ln in enumerate(lines) if ln.startswith(b"Frame,")) + 1
    complete_rows = len(lines) - 1 - header_lines  # the last piece has no newline: partial
    refused(cut, "1353", "--allow-truncated")
    table, report = convert(cut, allow_truncated=True)
    assert table.num_rows == complete_rows
    assert report.truncated == 1353 - complete_rows
    full, _ = convert(shared_data / "optitrack" / "test_markers_enabled.csv")
    np.testing.assert_array_equal(positions_array(table), positions_array(full)[:complete_rows])


def test_motive_cut_at_a_row_end_is_caught_by_the_header_count(
    shared_data: Path, tmp_path: Path
) -> None:
    lines = (shared_data / "optitrack" / "test_markers_enabled.csv").read_text().splitlines(True)
    cut = tmp_path / "rows.csv"
    cut.write_text("".join(lines[:100]))  # complete rows only
    data_rows = 100 - 7  # metadata, blank, Type, Name, ID, field and axis rows
    refused(cut, f"after {data_rows} of the 1353 frames")
    table, report = convert(cut, allow_truncated=True)
    assert table.num_rows == data_rows and report.truncated == 1353 - data_rows


def test_truncated_ntu_and_bvh_convert_complete_frames_only(
    shared_data: Path, tmp_path: Path
) -> None:
    ntu = (shared_data / "ntu" / "S001C001P001R001A001.skeleton").read_text()
    lines = ntu.splitlines(True)
    n_frames = int(lines[0])
    per_frame = 1 + 1 + 1 + 25  # body count, body info, joint count, 25 joints (1 body)
    cut = tmp_path / "cut.skeleton"
    cut.write_text("".join(lines[: 1 + 10 * per_frame + 5]) + "0.12")  # inside frame 10
    refused(cut, "frame 10", f"the {n_frames}")
    table, report = convert(cut, allow_truncated=True)
    assert table["frame"].to_pylist() == list(range(10))
    assert report.truncated == n_frames - 10

    bvh = (shared_data / "bvh" / "npybvh_cmu_example.bvh").read_text()
    head, motion = bvh.split("Frame Time:", 1)
    frame_lines = motion.splitlines(True)[1:]
    cut = tmp_path / "cut.bvh"
    cut.write_text(head + "Frame Time:" + motion.splitlines(True)[0] + "".join(frame_lines[:20])
                   + frame_lines[20][:15])  # fmt: skip
    refused(cut, "inside line", "partial row")
    table, report = convert(cut, allow_truncated=True)
    assert table.num_rows == 20 and report.truncated == 75 - 20


def test_kinect_csv_partial_last_row_is_never_converted(tmp_path: Path) -> None:
    rows = [kinect_row(1000 + 333_333 * k) for k in range(5)]
    path = write_kinect(tmp_path / "k.csv", [*rows[:4], rows[4][:-30]])  # cut inside row 5
    refused(path, "line 5", "partial row")
    table, report = convert(path, allow_truncated=True)
    assert table.num_rows == 4 and report.dropped["partial row at the end of a truncated file"] == 1
    complete = write_kinect(tmp_path / "nl.csv", [*rows[:4], rows[4].rstrip("\n")])
    assert convert(complete)[0].num_rows == 5  # only the final newline missing: complete


# --- absurd values ---------------------------------------------------------------------------


def test_absurd_coordinate_becomes_not_tracked_and_is_counted(tmp_path: Path) -> None:
    path = write_kinect(tmp_path / "k.csv", [kinect_row(1000), kinect_row(2000, "1e30"),
                                             kinect_row(3000, "1e39")])  # fmt: skip
    table, report = convert(path)
    pos, states = positions_array(table), tracking_array(table)
    assert np.isnan(pos[1, 3]).all() and states[1, 3] == 0
    assert np.isnan(pos[2, 3]).all() and states[2, 3] == 0  # beyond float32: was inf
    np.testing.assert_allclose(pos[0, 3], (0.5, 0.25, 2.0))
    assert (states[:, [j for j in range(J) if j != 3]] == TRACKED).all()
    assert report.invalid_joints == {INVALID_BEYOND: 1, INVALID_NOT_FINITE: 1}
    # The extent is configurable: 100 m accepts a 60 m joint that 50 m drops.
    far = write_kinect(tmp_path / "far.csv", [kinect_row(1000, "60")])
    assert tracking_array(convert(far)[0])[0, 3] == 0
    assert tracking_array(convert(far, max_extent_m=100.0)[0])[0, 3] == TRACKED


def azure_json(path: Path, frames: list[dict[str, object]]) -> Path:
    from converters.skeletons import AZURE_KINECT

    doc = {"bone_list": [], "frames": frames, "joint_names": list(AZURE_KINECT.joints),
           "k4abt_sdk_version": "1.1.0", "source_file": "x.mkv"}  # fmt: skip
    path.write_text(json.dumps(doc, sort_keys=True, allow_nan=True))
    return path


def az_frame(ts: object = 1000, body_id: object = 1, x: float = 10.0) -> dict[str, object]:
    return {"frame_id": 0, "timestamp_usec": ts, "num_bodies": 1,
            "bodies": [{"body_id": body_id, "joint_positions": [[x, 20.0, 2000.0]] * 32,
                        "joint_orientations": [[1.0, 0.0, 0.0, 0.0]] * 32}]}  # fmt: skip


def test_nan_and_infinity_in_azure_json_are_not_tracked(tmp_path: Path) -> None:
    path = azure_json(tmp_path / "a.json", [az_frame(1000), az_frame(2000, x=math.nan),
                                            az_frame(3000, x=math.inf)])  # fmt: skip
    table, report = convert(path)
    states = tracking_array(table)
    assert (states[0] == TRACKED).all() and (states[1:] == 0).all()
    assert report.invalid_joints[INVALID_NOT_FINITE] == 64


def arrow_file(path: Path, states: int = TRACKED, x: float = 0.5,
               edit_meta: object = None, report: object = None,
               missing: bool = False) -> Path:  # fmt: skip
    """A kinlog .arrow of two rows written with pyarrow directly (no bounds check), its
    metadata document passed through ``edit_meta`` and its report replaced by ``report``;
    with ``missing``, joint 2 of the second row is a plain missing joint (NaN, state 0)."""
    meta = StreamMeta(KINECT_V2, "kinect_v2_camera", "kinect_v2_csv", "x.csv", "0" * 64, "t",
                      30.0)  # fmt: skip
    schema = make_schema(meta)
    pos = np.full((2, J, 3), 0.5)
    pos[1, 0, 0] = x
    tracking = np.full((2, J), TRACKED)
    tracking[1, 1] = states
    if missing:
        pos[1, 2], tracking[1, 2] = np.nan, NOT_TRACKED
    batch = build_batch(schema, "x", np.arange(2), np.arange(2) * 33_000_000, np.zeros(2),
                        pos, tracking)  # fmt: skip
    if edit_meta is not None:
        doc = json.loads(schema.metadata[METADATA_KEY])
        edit_meta(doc)  # type: ignore[operator]
        schema = schema.with_metadata({METADATA_KEY: json.dumps(doc).encode()})
        batch = pa.RecordBatch.from_arrays(batch.columns, schema=schema)
    stored = json.dumps(report if report is not None else ConversionReport(2, 2).to_dict())
    with ipc.new_file(path, schema) as writer:
        writer.write_batch(batch)
        writer.write_batch(batch.slice(0, 0), custom_metadata={b"kinlog_report": stored})
    return path


def test_arrow_data_is_validated_not_only_its_schema(tmp_path: Path) -> None:
    refused(arrow_file(tmp_path / "s7.arrow", states=7), "tracking state 7")
    table, report = convert(arrow_file(tmp_path / "nan.arrow", x=math.nan))
    assert tracking_array(table)[1, 0] == 0 and report.invalid_joints[INVALID_NOT_FINITE] == 1
    # A valid file is read as the memory-mapped views it is: no copy of the positions; so is
    # one whose only odd joint is a plain missing one (NaN and not tracked), counted nowhere.
    for name, missing in (("ok.arrow", False), ("missing.arrow", True)):
        with ArrowReader(arrow_file(tmp_path / name, missing=missing)) as reader:
            batch = next(reader.batches())
            assert positions_array(batch).base is not None
            assert not positions_array(batch).flags.owndata
            assert np.isnan(positions_array(batch)[1, 2]).all() == missing
            assert not reader.report.invalid_joints


def _set(key: str, value: object) -> object:
    def edit(doc: dict[str, object]) -> None:
        sk = doc["skeleton"]
        assert isinstance(sk, dict)
        if key == "joints":
            sk["joints"] = value
        elif key == "bones":
            sk["bones"] = value
        else:
            doc[key] = value

    return edit


def test_arrow_metadata_with_duplicate_joints_or_unknown_bones_is_refused(tmp_path: Path) -> None:
    dup = ["SpineBase"] * 2 + list(KINECT_V2.joints[2:])
    refused(arrow_file(tmp_path / "d.arrow", edit_meta=_set("joints", dup)), "appears twice")
    refused(arrow_file(tmp_path / "b.arrow", edit_meta=_set("bones", [["Head", "Tail"]])),
            "bone")  # fmt: skip


@pytest.mark.parametrize("rate", [0, -30, 1e12, "30", math.nan])
def test_arrow_rate_out_of_bounds_is_refused(tmp_path: Path, rate: object) -> None:
    path = arrow_file(tmp_path / "r.arrow", edit_meta=_set("rate_hz", rate))
    refused(path, "frame rate")


@pytest.mark.parametrize("report", [{"records": "x", "rows": 2, "dropped": {}, "notes": []},
                                    {"records": 2, "rows": 2, "dropped": [], "notes": []},
                                    {"rows": 2}, [1, 2]])  # fmt: skip
def test_arrow_bad_report_metadata_is_refused(tmp_path: Path, report: object) -> None:
    refused(arrow_file(tmp_path / "rep.arrow", report=report), "report")


def test_corrupted_arrow_batches_are_conversion_errors(tmp_path: Path) -> None:
    """ArrowInvalid used to come out of get_batch, outside the guarded open: every 4-byte
    overwrite across the file now converts validly or is a ConversionError."""
    data = arrow_file(tmp_path / "a.arrow").read_bytes()
    for at in range(8, len(data) - 16, max(len(data) // 200, 1)):
        bad = tmp_path / "bad.arrow"
        bad.write_bytes(data[:at] + b"\x7f\xff\xff\x7f" + data[at + 4 :])
        try:
            table, _ = convert(bad)
        except ConversionError as err:
            assert str(err).startswith(str(bad))
            continue
        assert np.isin(tracking_array(table), (0, 1, 2)).all()


# --- overflowing timestamps and ids ----------------------------------------------------------


def test_kinect_ticks_beyond_the_ns_range_are_refused(tmp_path: Path) -> None:
    path = write_kinect(tmp_path / "k.csv", [kinect_row(1000), kinect_row(10**17)])
    refused(path, "timestamp (ticks)", "beyond the timestamp range")


def test_bvh_absurd_frame_time_is_refused(shared_data: Path, tmp_path: Path) -> None:
    text = (shared_data / "bvh" / "npybvh_cmu_example.bvh").read_text()
    head, rest = text.split("Frame Time:", 1)
    path = tmp_path / "slow.bvh"
    path.write_text(head + "Frame Time: 1e12\n" + rest.split("\n", 1)[1])
    refused(path, "frame rate", "Hz")


@pytest.mark.parametrize("ts", [10**17, "12", True, 1.9, 2**64])
def test_azure_json_timestamps_must_be_integers_in_range(tmp_path: Path, ts: object) -> None:
    path = azure_json(tmp_path / "t.json", [az_frame(ts)])
    refused(path, "timestamp_usec", "record 0")


@pytest.mark.parametrize("body", [2**64, "1", 1.5])
def test_ids_beyond_int64_or_not_integers_are_refused(tmp_path: Path, body: object) -> None:
    refused(azure_json(tmp_path / "b.json", [az_frame(body_id=body)]), "body_id")


def test_azure_csv_ids_beyond_int64_are_refused(tmp_path: Path) -> None:
    from converters.skeletons import AZURE_KINECT

    cols = ["timestamp", "body_idx"] + [f"{j} ({s})" for j in AZURE_KINECT.joints for s in "cxyz"]
    row = ";".join(["1000", "1e20"] + ["2;1.0;2.0;3.0"] * 32)
    path = tmp_path / "a.csv"
    path.write_text(";".join(cols) + "\n" + row + "\n")
    refused(path, "body_idx", "int64", "line 2")


def test_ntu_body_id_beyond_int64_is_refused(shared_data: Path, tmp_path: Path) -> None:
    lines = (shared_data / "ntu" / "S001C001P001R001A001.skeleton").read_text().splitlines(True)
    info = lines[2].split()
    lines[2] = " ".join([str(2**64), *info[1:]]) + "\n"
    path = tmp_path / "id.skeleton"
    path.write_text("".join(lines))
    refused(path, "body id", "int64", "line 3")


# --- tracebacks become ConversionError -------------------------------------------------------


def test_deeply_nested_json_is_a_conversion_error(tmp_path: Path) -> None:
    path = azure_json(tmp_path / "deep.json", [az_frame()])
    text = path.read_text().replace('"frames": [', '"frames": [' + "[" * 100_000, 1)
    path.write_text(text)
    refused(path, "record 0")


@pytest.mark.parametrize(
    "text, key",
    [('joints = "x"', "joints"), ("order = 5", "order"), ("bones = 5\norder = ['a']", "bones"),
     ("stamp_tolerance_ms = nan\norder = ['a']", "stamp_tolerance_ms"),
     ("stamp_tolerance_ms = true\norder = ['a']", "stamp_tolerance_ms"),
     ("skeleton = 3\norder = ['a']", "skeleton"), ("[joints]\na = 1", "joints")],
)  # fmt: skip
def test_mapping_values_of_the_wrong_type_name_their_key(tmp_path: Path, text: str,
                                                         key: str) -> None:  # fmt: skip
    path = tmp_path / "m.toml"
    path.write_text(text + "\n")
    with pytest.raises(ConversionError) as info:
        load_mapping(path)
    assert info.value.where == key and key in str(info.value)


def test_header_only_azure_csv_is_an_error(tmp_path: Path) -> None:
    from converters.skeletons import AZURE_KINECT

    cols = ["timestamp", "body_idx"] + [f"{j} ({s})" for j in AZURE_KINECT.joints for s in "cxyz"]
    path = tmp_path / "empty.csv"
    path.write_text(";".join(cols) + "\n")
    refused(path, "no frames")


def test_rate_bounds() -> None:
    for rate in (30.0, 0.01, 10_000, None):
        check_rate(rate, "x")
    for bad in (0, -30, 1e12, math.inf, math.nan, "30", True, 1e-5):
        with pytest.raises(ConversionError):
            check_rate(bad, "x")


# --- messages that say what to do ------------------------------------------------------------


def test_motive_export_without_assets_says_so(tmp_path: Path) -> None:
    path = tmp_path / "empty_take.csv"
    path.write_text(
        "Format Version,1.23,Take Name,t,Export Frame Rate,120,Total Exported Frames,2,"
        "Rotation Type,Quaternion,Length Units,Millimeters\n\n"
        "Frame,Time (Seconds)\n0,0.000\n1,0.008\n"
    )
    refused(path, "no assets", "export again")


def test_azure_orientation_csv_alone_points_to_orientations(shared_data: Path) -> None:
    path = shared_data / "azure-dual" / "set01_master_orientations_3d.csv"
    refused(path, "--orientations", "orientation export")


def test_orientations_of_another_take_warn_with_a_count(shared_data: Path) -> None:
    folder = shared_data / "azure-dual"
    positions = folder / "set01_master_positions_3d.csv"
    lines = sum(1 for ln in positions.read_text().splitlines()[1:] if ln.strip())
    _, report = convert(positions, orientations=folder / "set01_sub_orientations_3d.csv")
    warning = [n for n in report.notes if n.startswith("warning:")]
    assert len(warning) == 1 and f"none of the {lines} position rows" in warning[0], report.notes


def _sweep(path: Path, folder: Path, options: dict[str, object], points: int = 120) -> Counter[str]:
    """Overwrite 4 bytes at ``points`` evenly spaced offsets of ``path``; each mutant must
    convert to valid states or raise ConversionError. The causes of the errors, by type."""
    data = path.read_bytes()
    causes: Counter[str] = Counter()
    for at in range(16, len(data) - 4, max((len(data) - 20) // points, 1)):
        bad = folder / f"bad{path.suffix}"
        bad.write_bytes(data[:at] + b"\xff\x7f\x00\xfe" + data[at + 4 :])
        try:
            table, _ = convert(bad, **options)
        except ConversionError as err:
            assert str(err).startswith(str(bad)) and "\n" not in str(err)
            causes[type(err.__cause__).__name__] += 1
            continue
        assert np.isin(tracking_array(table), (0, 1, 2)).all()
    return causes


@pytest.mark.parametrize("kind", ["ros1_lz4", "ros2_sqlite3", "ros2_mcap", "kinlog_mcap"])
def test_damaged_binary_files_raise_only_conversion_errors(tmp_path: Path, kind: str) -> None:
    """ROS 1 (AssertionError, KeyError), ROS 2 (apsw.CorruptError, MemoryError,
    UnicodeDecodeError) and kinlog MCAP (ZstdError) used to escape as tracebacks."""
    from converters.kinlog_mcap import KinlogMcapWriter
    from kinlog.simulate.samples import wave_motion, write_ros_bag

    motion = wave_motion(8, n_bodies=2)
    if kind == "ros1_lz4":
        path = tmp_path / "g.bag"
        write_ros_bag(path, motion, "openni_tf", compression="lz4")
    else:
        storage = "sqlite3" if kind == "ros2_sqlite3" else "mcap"
        folder = tmp_path / "bag"
        write_ros_bag(folder, motion, "azure_markers", ros=2, storage=storage)
        path = next(p for p in folder.iterdir() if p.suffix in (".db3", ".mcap"))
        if kind == "kinlog_mcap":
            table, _ = convert(path)
            path = tmp_path / "k.mcap"
            with KinlogMcapWriter(path) as writer:
                stream = writer.add_stream("k", table.schema)
                for batch in table.to_batches():
                    writer.write(stream, batch)
    assert convert(path)[0].num_rows > 0  # the undamaged file converts
    causes = _sweep(path, tmp_path, {}, points=20)
    assert sum(causes.values()) > 0
