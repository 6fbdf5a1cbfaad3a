"""The common schema: Arrow file round trip, zero-copy views, metadata validation."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

from converters.arrow_file import ArrowReader, write_arrow
from converters.errors import ConversionError
from converters.ntu import NtuReader
from converters.registry import detect, open_reader
from converters.schema import METADATA_KEY, StreamMeta, positions_array
from converters.skeletons import AZURE_KINECT, KINECT_V2, joint_map
from kinlog.simulate.samples import wave_motion, write_ntu


@pytest.fixture
def converted(tmp_path: Path) -> tuple[Path, Path]:
    src = tmp_path / "s.skeleton"
    write_ntu(src, wave_motion(50, n_bodies=2))
    out = tmp_path / "s.arrow"
    with NtuReader(src, source="kinect_a", batch_rows=16) as reader:
        write_arrow(out, reader.schema, reader.batches(), reader.report)
    return src, out


def test_arrow_round_trip_keeps_rows_metadata_and_report(converted: tuple[Path, Path]) -> None:
    src, out = converted
    with NtuReader(src, source="kinect_a") as reader:
        direct = pa.Table.from_batches(list(reader.batches()))
    plain = ipc.open_file(out).read_all()  # any Arrow tool reads it
    assert plain.num_rows == direct.num_rows
    with ArrowReader(out) as back:
        table = back.read_all()
        assert back.report.rows == direct.num_rows
        assert back.meta.skeleton is KINECT_V2
        assert back.meta.source_format == "ntu_skeleton"
        assert back.meta.source_sha256 == hashlib.sha256(src.read_bytes()).hexdigest()
    assert table.equals(direct)
    assert set(table["source"].to_pylist()) == {"kinect_a"}
    doc = json.loads(plain.schema.metadata[METADATA_KEY])
    assert doc["units"] == "m" and doc["coordinates"] == "kinect_v2_camera"
    assert len(doc["skeleton"]["joints"]) == 25 and len(doc["skeleton"]["bones"]) == 24


def test_positions_view_is_zero_copy(converted: tuple[Path, Path]) -> None:
    _, out = converted
    with ArrowReader(out) as reader:
        batch = next(reader.batches())
    view = positions_array(batch)
    assert view.shape == (batch.num_rows, 25, 3) and view.dtype == np.float32
    buffer = batch.column("positions").flatten().flatten().buffers()[1]
    assert view.__array_interface__["data"][0] == buffer.address
    assert np.allclose(view[0, 0], batch.column("positions")[0][0].as_py())


def _rewrite_metadata(out: Path, change) -> Path:
    table = ipc.open_file(out).read_all()
    doc = json.loads(table.schema.metadata[METADATA_KEY])
    change(doc)
    bad = out.with_name("bad.arrow")
    table = table.replace_schema_metadata({METADATA_KEY: json.dumps(doc).encode()})
    with ipc.new_file(bad, table.schema) as writer:
        writer.write_table(table)
    return bad


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda d: d.update(schema_version=99), "schema version 99 is not supported"),
        (lambda d: d.pop("skeleton"), "malformed kinlog metadata"),
        (lambda d: d.update(units="mm"), "unsupported units"),
    ],
)
def test_reader_refuses_what_it_does_not_understand(converted, change, words: str) -> None:
    bad = _rewrite_metadata(converted[1], change)
    with pytest.raises(ConversionError, match=words), ArrowReader(bad):
        pass


def test_foreign_arrow_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "foreign.arrow"
    table = pa.table({"x": [1, 2]})
    with ipc.new_file(path, table.schema) as writer:
        writer.write_table(table)
    with pytest.raises(ConversionError, match="not a kinlog skeleton stream"), open_reader(path):
        pass


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    src = tmp_path / "s.skeleton"
    write_ntu(src, wave_motion(10))
    src.write_text(src.read_text()[:-200])  # truncated: fails in the last frame
    out = tmp_path / "out.arrow"
    with pytest.raises(ConversionError), NtuReader(src) as reader:
        write_arrow(out, reader.schema, reader.batches(), reader.report)
    assert list(tmp_path.iterdir()) == [src]


def test_registry_detects_by_content_and_refuses_raw_recordings(tmp_path: Path) -> None:
    src = tmp_path / "capture.txt"  # wrong suffix: content decides
    write_ntu(src, wave_motion(3))
    assert detect(src).name == "ntu_skeleton"
    for suffix, words in ((".mkv", "offline_processor"), (".xef", "Kinect Studio")):
        raw = tmp_path / f"rec{suffix}"
        raw.write_bytes(b"\x1aE\xdf\xa3")
        with pytest.raises(ConversionError, match=words):
            detect(raw)
    with pytest.raises(ConversionError, match="takes no option 'orientations'"):
        open_reader(src, orientations=src)
    with pytest.raises(ConversionError, match="unknown format"):
        open_reader(src, format="nope")


def test_stream_meta_survives_json() -> None:
    meta = StreamMeta(AZURE_KINECT, "azure_depth_camera", "azure_kinect_csv", "a.csv", "0" * 64,
                      "test", rate_hz=30.0)  # fmt: skip
    schema = pa.schema([], metadata={METADATA_KEY: meta.to_json().encode()})
    with pytest.raises(ConversionError, match="lacks the column 'source'"):
        StreamMeta.from_schema(schema)


def test_azure_to_kinect_v2_map_is_anatomical() -> None:
    mapping = joint_map(AZURE_KINECT, KINECT_V2)
    assert len(set(mapping.tolist())) == 25
    names = {v2: AZURE_KINECT.joints[a] for v2, a in zip(KINECT_V2.joints, mapping, strict=True)}
    assert names["SpineBase"] == "PELVIS" and names["KneeLeft"] == "KNEE_LEFT"
    assert names["HandTipRight"] == "HANDTIP_RIGHT" and names["SpineShoulder"] == "SPINE_CHEST"
    # Left/right pairs map onto left/right pairs.
    v2_pairs = {(KINECT_V2.joints[a], KINECT_V2.joints[b]) for a, b in KINECT_V2.left_right}
    az_pairs = {
        (AZURE_KINECT.joints[a], AZURE_KINECT.joints[b]) for a, b in AZURE_KINECT.left_right
    }
    assert {(names[a], names[b]) for a, b in v2_pairs} <= az_pairs
    assert len(KINECT_V2.evaluation) == 16


def test_take_rows_matches_take_without_combining_chunks() -> None:
    from converters.schema import take_rows

    batches = [pa.record_batch({"a": np.arange(i * 10, i * 10 + 10)}) for i in range(5)]
    table = pa.Table.from_batches(batches)
    for rows in ([3, 15, 47, 0, 22], [0, 1, 2], [49], [12, 12, 3], list(range(50))[::-1]):
        got = take_rows(table, np.array(rows)).column("a").to_pylist()
        assert got == list(rows)  # row r of this table holds the value r
