"""Row selection while converting: a time window (``--start``/``--end``) and one body
(``--body``), applied to a reader's batches as they stream by.

Times: a plain number is **seconds from the stream's first timestamp** (the first row's
``timestamp_ns`` in file order; ``--start 2.5``); a number with the suffix ``ns`` is an
**absolute** ``timestamp_ns`` (``--start 1700000000000000000ns``, as ``inspect --json`` and
the rows show them). The window is half-open, ``start <= t < end``, so consecutive windows
split a stream without sharing a row. Every row left out is counted in the conversion report
under its reason (``before --start``, ``after --end``, ``other body (--body)``), so the
accounting "converted or dropped with a reason" still holds.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from converters.base import ConversionReport
from kinlog.errors import KinlogError

_NS = re.compile(r"^\s*(-?\d+)\s*ns\s*$")
_SECONDS = re.compile(r"^\s*(-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)\s*s?\s*$")


@dataclass(frozen=True)
class TimeBound:
    """One end of the window: ``value`` ns, absolute or relative to the first timestamp."""

    value: int
    absolute: bool

    def resolve(self, first_ns: int) -> int:
        """The bound as an absolute ``timestamp_ns``."""
        return self.value if self.absolute else first_ns + self.value


def parse_time(text: str, option: str) -> TimeBound:
    """``"2.5"`` / ``"2.5s"`` (seconds from the first timestamp) or ``"123ns"`` (absolute)."""
    if match := _NS.match(text):
        return TimeBound(int(match.group(1)), True)
    if match := _SECONDS.match(text):
        return TimeBound(round(float(match.group(1)) * 1e9), False)
    raise KinlogError(
        f"{option} takes seconds from the stream's first timestamp (e.g. 2.5) or an absolute "
        f"timestamp in ns with the suffix ns (e.g. 1700000000000000000ns), not {text!r}"
    )


@dataclass
class RowSelection:
    """Which rows to keep; :meth:`apply` filters a batch stream and counts what it drops."""

    start: TimeBound | None = None
    end: TimeBound | None = None
    body: int | None = None
    _first_ns: int | None = None

    @property
    def active(self) -> bool:
        """Whether anything is selected at all."""
        return self.start is not None or self.end is not None or self.body is not None

    def apply(
        self, batches: Iterable[pa.RecordBatch], report: ConversionReport
    ) -> Iterator[pa.RecordBatch]:
        """The kept rows of ``batches``; ``report.rows`` and ``report.dropped`` updated as
        each batch passes (the reader fills the report while it yields)."""
        for batch in batches:
            if not self.active or batch.num_rows == 0:
                yield batch
                continue
            times = batch.column("timestamp_ns").to_numpy()
            if self._first_ns is None:
                self._first_ns = int(times[0])
            keep = np.ones(batch.num_rows, dtype=bool)
            drops = []
            if self.start is not None:
                drops.append(("before --start", times < self.start.resolve(self._first_ns)))
            if self.end is not None:
                drops.append(("after --end", times >= self.end.resolve(self._first_ns)))
            if self.body is not None:
                drops.append(
                    ("other body (--body)", batch.column("body_id").to_numpy() != self.body)
                )
            for reason, drop in drops:  # a row is counted once, under its first reason
                n = int((keep & drop).sum())
                if n:
                    report.dropped[reason] += n
                keep &= ~drop
            report.rows -= int((~keep).sum())
            yield batch.filter(pa.array(keep))

    def note(self) -> str:
        """What was selected, for the conversion report."""
        parts = []
        for label, bound in (("start", self.start), ("end", self.end)):
            if bound is not None:
                where = f"{bound.value} ns" if bound.absolute else f"{bound.value / 1e9:g} s"
                parts.append(f"{label} {where}" + ("" if bound.absolute else " from the first row"))
        if self.body is not None:
            parts.append(f"body {self.body}")
        return "selected rows: " + ", ".join(parts)
