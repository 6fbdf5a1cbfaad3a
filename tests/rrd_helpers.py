"""Reading .rrd files back in tests: every entity's columns, frame-sorted."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun.chunk as rrc


def read_rrd(path: Path) -> tuple[dict[str, dict[str, list]], set[str], int]:
    """Per entity: its columns by name over all chunks, frame-sorted; static entities; and
    the number of blueprint stores."""
    reader = rrc.RrdReader(path)
    columns: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    static: set[str] = set()
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        if chunk.is_static:
            static.add(chunk.entity_path)
            continue
        for name in batch.schema.names:
            column = batch.column(name)
            if pa.types.is_duration(column.type) or pa.types.is_timestamp(column.type):
                column = column.cast(pa.int64())  # ns; timedelta cannot hold them
            columns[chunk.entity_path][name].extend(column.to_pylist())
    for entity in columns.values():
        if "frame" in entity:
            order = np.argsort(entity["frame"], kind="stable")
            for name in list(entity):
                entity[name] = [entity[name][i] for i in order]
    return columns, static, len(reader.blueprints())


def read_static(path: Path) -> dict[str, dict[str, list]]:
    """Per static entity: its static columns by name (the last value logged wins)."""
    static: dict[str, dict[str, list]] = defaultdict(dict)
    for chunk in rrc.RrdReader(path).stream():
        if not chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name != "rerun.controls.RowId":
                static[chunk.entity_path][name] = batch.column(name).to_pylist()[-1]
    return static


def recording_ids(path: Path) -> list[str]:
    """The recording ids of the data stores in an .rrd."""
    return [store.recording_id for store in rrc.RrdReader(path).recordings()]


def stacked(columns: dict[str, dict[str, list]], entities: list[str]) -> np.ndarray:
    """(frames, len(entities), series) scalars of several entities with one value list per
    frame each (per-sensor quantities), NaN for null."""

    def rows(entity: str) -> np.ndarray:
        values = columns[entity]["Scalars:scalars"]
        return np.array([[np.nan if v is None else v for v in row] for row in values], float)

    return np.stack([rows(e) for e in entities], axis=1)
