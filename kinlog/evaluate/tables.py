"""Markdown tables of an evaluation: per method, and per motion."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from kinlog.evaluate.metrics import MethodMetrics

if TYPE_CHECKING:
    from kinlog.evaluate.run import SessionEvaluation


def method_table(methods: Mapping[str, MethodMetrics]) -> str:
    """A Markdown table, one row per method."""
    rows = [
        "| method | mean cm | std cm | RMSE cm | PCK@5cm | PCK@10cm | jitter m/s^2 "
        "| bone std cm | coverage |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in methods.items():
        o = r.overall
        cells = [
            format_cell(o.mean_cm),
            format_cell(o.std_cm),
            format_cell(o.rmse_cm),
            _pct(o.pck5),
            _pct(o.pck10),
            format_cell(o.jitter_ms2),
            format_cell(r.bone_std_cm),
            _pct(o.coverage),
        ]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def motion_table(sessions: Sequence[SessionEvaluation]) -> str:
    """A Markdown table of mean errors, one row per method, one column per motion."""
    names = list(sessions[0].methods)
    rows = [
        "| method | " + " | ".join(s.name for s in sessions) + " |",
        "|---|" + "---:|" * len(sessions),
    ]
    for m in names:
        cells = " | ".join(format_cell(s.methods[m].overall.mean_cm) for s in sessions)
        rows.append(f"| {m} | {cells} |")
    return "\n".join(rows)


def format_cell(value: float, digits: int = 2) -> str:
    """A table cell: ``value`` to ``digits`` decimals, n/a for NaN."""
    return f"{value:.{digits}f}" if math.isfinite(value) else "n/a"


def _pct(value: float) -> str:
    return f"{100 * value:.1f} %" if math.isfinite(value) else "n/a"
