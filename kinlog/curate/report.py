"""The curation summary a person reads: Markdown tables of flags and the worst items, and the
figures beside them."""

from __future__ import annotations

from collections import Counter
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from converters.arrow_file import atomic_path
from converters.schema import (
    kinlog_version,
)
from converters.skeletons import KINECT_V2
from kinlog.curate.items import FILE, SESSION
from kinlog.curate.metrics import ERROR_WEIGHT, LOW_TRACKING, RULES

WORST_ROWS = 20
"""Rows in the Markdown summary's worst-items table."""


def _cell(value: Any, spec: str = ".3g") -> str:
    """A table cell: blank for null, ``|`` escaped."""
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return ""
    text = format(value, spec) if isinstance(value, float) else str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def flag_counts(rows: list[dict[str, Any]]) -> dict[str, int]:
    """Rows per flag, every known flag listed (zero included), in report order."""
    counts = Counter(f for row in rows for f in row["flags"])
    return {flag: counts[flag] for flag in ("error", "duplicate", *(r.flag for r in RULES))}


def flags_table(rows: list[dict[str, Any]]) -> list[str]:
    """The flags histogram with each rule."""
    means = {"error": "the item or source failed (message in `error`)",
             "duplicate": "same sha256 as an earlier item (`duplicate_of`)"}  # fmt: skip
    means |= {r.flag: f"{r.means} (`{r.column}`)" for r in RULES}
    lines = ["| flag | rows | rule |", "|---|---:|---|"]
    lines += [f"| {flag} | {n} | {means[flag]} |" for flag, n in flag_counts(rows).items()]
    return lines


def worst_table(rows: list[dict[str, Any]]) -> list[str]:
    """The WORST_ROWS rows of highest badness."""
    worst = sorted(rows, key=lambda r: (-r["badness"], r["item_id"]))[:WORST_ROWS]
    lines = [
        "| item | badness | flags | tracked | dropped | jitter m/s² | bone CV | swaps | "
        "disagree cm | error or notes |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in worst:
        disagree = None if r["disagreement_m"] is None else 100 * r["disagreement_m"]
        remark = r["error"] or "; ".join(r["notes"] or [])
        lines.append("| " + " | ".join([
            f"`{_cell(r['item_id'])}`", _cell(r["badness"], ".2f"), _cell(", ".join(r["flags"])),
            _cell(r["tracked_share"], ".2f"), _cell(r["dropped_frames"]),
            _cell(r["jitter_ms2"], ".1f"), _cell(r["bone_cv"], ".3f"), _cell(r["swap_events"]),
            _cell(disagree, ".1f"), _cell(remark)]) + " |")  # fmt: skip
    return lines


def summary_markdown(rows: list[dict[str, Any]], corpus: Path, skipped: list[str],
                     plots: list[Path], base: Path) -> str:  # fmt: skip
    """REPORT.md: counts, the flags histogram, the worst items first, skipped files, plots."""
    kinds = Counter(kind for _, kind in {(r["path"], r["kind"]) for r in rows})
    counts = flag_counts(rows)
    lines = [
        "# Curation report", "",
        f"Corpus `{corpus}`, kinlog {kinlog_version()}, "
        f"{datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}.", "",
        f"- {kinds[SESSION] + kinds[FILE]} items ({kinds[SESSION]} sessions, {kinds[FILE]} "
        f"files) in {len(rows)} rows; {sum(bool(r['flags']) for r in rows)} rows flagged",
        f"- {counts['error']} error rows, {counts['duplicate']} duplicate rows",
        f"- {len(skipped)} files skipped (no converter reads their suffix)", "",
        "## Flags", "", *flags_table(rows), "",
        "## Worst items first", "",
        f"Badness: {ERROR_WEIGHT:g} for an error, plus one per other flag, plus (1 - tracked "
        "share).", "", *worst_table(rows), "",
    ]  # fmt: skip
    if skipped:
        shown = [f"- `{_cell(p)}`" for p in skipped[:WORST_ROWS]]
        more = len(skipped) - len(shown)
        lines += ["## Skipped files", "", *shown, *([f"- and {more} more"] if more else []), ""]
    lines += ["## Plots", ""] + [f"![{p.stem}]({p.relative_to(base).as_posix()})" for p in plots]
    return "\n".join(lines) + "\n"


def _save_png(figure: Figure, path: Path) -> Path:
    FigureCanvasAgg(figure)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    return path


def tracked_share_figure(rows: list[dict[str, Any]], path: Path) -> Path:
    """Tracked share of every measured row, sorted, with the low_tracking threshold."""
    shares = np.sort([r["tracked_share"] for r in rows if r["tracked_share"] is not None])
    figure = Figure(figsize=(7.0, 4.0), layout="constrained")
    axes = figure.add_subplot()
    axes.plot(np.arange(1, len(shares) + 1), shares, marker="." if len(shares) < 200 else "")
    axes.axhline(LOW_TRACKING, color="tab:red", linestyle="--", label="low_tracking")
    axes.set(xlabel="rows, sorted", ylabel="tracked share", ylim=(0, 1.02),
             title="Tracked share per item and source")  # fmt: skip
    axes.legend(loc="lower right")
    return _save_png(figure, path)


def flags_figure(rows: list[dict[str, Any]], path: Path) -> Path:
    """Rows per flag."""
    counts = flag_counts(rows)
    figure = Figure(figsize=(7.0, 4.0), layout="constrained")
    axes = figure.add_subplot()
    axes.barh(list(counts)[::-1], list(counts.values())[::-1], color="tab:orange")
    axes.set(xlabel="rows", title="Flags")
    return _save_png(figure, path)


def joint_tracking_figure(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """Mean tracked share per Kinect v2 joint over the rows that have per-joint shares."""
    lists = [r["joint_tracked"] for r in rows if r["joint_tracked"] is not None]
    if not lists:
        return None
    figure = Figure(figsize=(7.0, 6.0), layout="constrained")
    axes = figure.add_subplot()
    axes.barh(list(KINECT_V2.joints)[::-1], np.mean(lists, axis=0)[::-1])
    axes.set(xlabel="tracked share", xlim=(0, 1),
             title=f"Tracked share per joint (mean over {len(lists)} Kinect rows)")  # fmt: skip
    return _save_png(figure, path)


def summary_paths(report: Path) -> tuple[Path, Path]:
    """REPORT.md and REPORT_plots/ beside the Parquet report."""
    return report.with_suffix(".md"), report.with_name(report.stem + "_plots")


def write_summary(table: pa.Table, report: Path, corpus: Path, skipped: list[str]) -> Path:
    """REPORT.md beside the Parquet, its plots in ``REPORT_plots/``."""
    markdown, plots_dir = summary_paths(report)
    plots_dir.mkdir(parents=True, exist_ok=True)
    rows = table.to_pylist()
    plots = [tracked_share_figure(rows, plots_dir / "tracked_share.png"),
             flags_figure(rows, plots_dir / "flags.png"),
             joint_tracking_figure(rows, plots_dir / "joint_tracking.png")]  # fmt: skip
    text = summary_markdown(rows, corpus, skipped, [p for p in plots if p], report.parent)
    with atomic_path(markdown) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return markdown
