"""What a converted value may be: the bounds every reader checks its input against.

Bad input must never become silent wrong data. Each reader range-checks integers (timestamps,
ids) *before* any arithmetic, so nothing wraps, and :func:`validate_batch`, which the base
reader applies to every batch of every format, checks what the batch holds: tracking states
in the schema's set, timestamps inside :data:`TIMESTAMP_LIMIT_NS`, and positions finite and
within the extent (default :data:`POSITION_EXTENT_M`). A position that fails is not refused
but set not tracked (NaN, state 0) and counted in the report's ``invalid_joints``, so one
glitched joint sample does not cost a whole recording; a state or timestamp that fails is a
:class:`ConversionError`, since no repair of it would be honest.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa

from converters.errors import ConversionError
from converters.schema import (
    NOT_TRACKED,
    TRACKED,
    fixed_list_array,
    positions_array,
    tracking_array,
)

POSITION_EXTENT_M = 50.0
"""Largest distance from the sensor (or the lab origin) a joint may be on any axis, metres.
Depth sensors see to about 10 m and mocap volumes span a few tens of metres; a coordinate
beyond 50 m is a glitch, a wrong unit or a damaged file. Configurable per reader
(``max_extent_m``) for outdoor captures."""

TIMESTAMP_LIMIT_NS = 2**62
"""Largest magnitude of a timestamp (and of a frame number), ns: about 146 years either side
of the epoch, so Unix-time stamps and device clocks fit, and the difference of any two
in-range timestamps still fits int64 (sorting, gaps and rates never overflow)."""

INT64_MAX = 2**63 - 1
"""Largest id (body id, frame id) a file may hold: the schema's int64."""

MIN_RATE_HZ = 0.01
"""Slowest frame rate accepted: one frame per 100 s. Anything slower is a misread header
(e.g. a BVH ``Frame Time`` in the wrong unit), and would put frame times years apart."""

MAX_RATE_HZ = 10_000.0
"""Fastest frame rate accepted: 10 kHz, above any skeleton or marker system (high-speed mocap
runs at 1-2 kHz); analog rates are not frame rates."""

INVALID_NOT_FINITE = "position not finite (set not tracked)"
INVALID_BEYOND = "position beyond the extent (set not tracked)"


def check_rate(rate_hz: object, path: str | Path | None, where: str | None = None) -> None:
    """Refuse a frame rate that is not a finite number in [MIN_RATE_HZ, MAX_RATE_HZ];
    ``None`` (the format states no rate) passes."""
    if rate_hz is None:
        return
    ok = isinstance(rate_hz, int | float) and not isinstance(rate_hz, bool)
    if not ok or not (MIN_RATE_HZ <= float(rate_hz) <= MAX_RATE_HZ):  # type: ignore[arg-type]
        raise ConversionError(
            path,
            f"frame rate {rate_hz!r} Hz is not a number between {MIN_RATE_HZ:g} and "
            f"{MAX_RATE_HZ:g} Hz: a damaged header or a rate in the wrong unit",
            where,
        )


def check_int(value: object, what: str, path: str | Path | None, where: str | None,
              low: int = -INT64_MAX - 1, high: int = INT64_MAX) -> int:  # fmt: skip
    """``value`` as an int when it is an integer (not a bool, float or string) in
    [low, high]; else a ConversionError naming ``what``."""
    if type(value) is not int:
        raise ConversionError(path, f"{what} {value!r} is not an integer", where)
    if not low <= value <= high:
        raise ConversionError(path, f"{what} {value} is out of range [{low}, {high}]", where)
    return value


def scaled_ns(values: np.ndarray, factor: int, what: str, path: str | Path | None,
              where: str | None = None) -> np.ndarray:  # fmt: skip
    """Integer clock values (int64) times ``factor`` ns per unit, refused when the product
    would leave +-TIMESTAMP_LIMIT_NS: checked before multiplying, so nothing wraps."""
    values = np.asarray(values, dtype=np.int64)
    limit = TIMESTAMP_LIMIT_NS // factor
    bad = np.flatnonzero(np.abs(values) > limit) if values.size else np.empty(0, np.intp)
    if bad.size:
        raise ConversionError(
            path,
            f"{what} {int(values[bad[0]])} is beyond the timestamp range "
            f"(+-{limit:.3g}; +-2**62 ns)",
            where,
        )
    return values * factor


def float_ns(seconds_ns: np.ndarray, what: str, path: str | Path | None,
             where: str | None = None) -> np.ndarray:  # fmt: skip
    """Float nanoseconds rounded to int64, refused when not finite or beyond the limit
    (``astype`` of such a float is undefined: it wraps to -9.2e18 on x86)."""
    values = np.asarray(seconds_ns, dtype=np.float64)
    bad = np.flatnonzero(~(np.abs(values) <= TIMESTAMP_LIMIT_NS))
    if bad.size:
        raise ConversionError(
            path, f"{what} {values[bad[0]]:g} ns is beyond the timestamp range (+-2**62 ns)", where
        )
    return np.round(values).astype(np.int64)


def validate_batch(
    batch: pa.RecordBatch,
    path: str | Path | None,
    invalid: Counter[str],
    extent_m: float = POSITION_EXTENT_M,
    where: str | None = None,
) -> pa.RecordBatch:
    """``batch`` checked against the bounds: returned as is (no copy) when valid.

    Refuses tracking states outside {0, 1, 2} and timestamps or frame numbers beyond
    +-TIMESTAMP_LIMIT_NS. Joints whose position is not finite or beyond ``extent_m`` on an
    axis become NaN with state 0; ``invalid`` counts them by reason (a joint already NaN and
    not tracked is a plain missing joint and is not counted).
    """
    if batch.num_rows == 0:
        return batch
    states = tracking_array(batch)
    if states.size and int(states.max()) > TRACKED:
        row, joint = np.argwhere(states > TRACKED)[0]
        raise ConversionError(
            path,
            f"tracking state {int(states[row, joint])} (joint {joint}) is not 0, 1 or 2",
            where or f"row {row} of the batch",
        )
    for name in ("timestamp_ns", "device_timestamp_ns", "frame"):
        col = batch.column(name).to_numpy(zero_copy_only=False)
        beyond = np.abs(col.astype(np.float64)) > TIMESTAMP_LIMIT_NS
        if beyond.any():
            row = int(np.argmax(beyond))
            raise ConversionError(
                path,
                f"{name} {int(col[row])} is beyond +-2**62",
                where or f"row {row} of the batch",
            )
    positions = positions_array(batch)
    within = np.abs(positions) <= extent_m  # NaN compares False
    good = within[..., 0] & within[..., 1] & within[..., 2]  # all(axis=2), ten times faster
    if good.all():
        return batch
    nan = np.isnan(positions)
    missing = nan[..., 0] & nan[..., 1] & nan[..., 2] & (states == NOT_TRACKED)
    bad = ~good & ~missing
    if not bad.any():  # only plain missing joints (NaN, not tracked): nothing to fix
        return batch
    finite = np.isfinite(positions).all(axis=2)
    invalid[INVALID_NOT_FINITE] += int((bad & ~finite).sum())
    invalid[INVALID_BEYOND] += int((bad & finite).sum())
    fixed_pos = np.where(good[..., None], positions, np.float32(np.nan)).astype(np.float32)
    fixed_states = np.where(good, states, NOT_TRACKED).astype(np.uint8)
    columns = list(batch.columns)
    for name, values in (("positions", fixed_pos), ("tracking_state", fixed_states)):
        i = batch.schema.get_field_index(name)
        columns[i] = fixed_list_array(values, batch.schema.field(name).type)
    return pa.RecordBatch.from_arrays(columns, schema=batch.schema)
