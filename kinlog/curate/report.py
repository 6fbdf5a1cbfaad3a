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
from kinlog.curate.metrics import ERROR_WEIGHT, LOW_TRACKING, RULES, companion_of, is_mocap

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


def companions(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """The rows that are items in their own right, and the companion files among the error
    rows (an Azure orientation CSV -> the positions file it is read with)."""
    paths = {r["path"] for r in rows if r.get("path")}
    found: dict[str, str] = {}
    kept = []
    for row in rows:
        partner = companion_of(row.get("path") or "", paths) if row.get("error") else None
        if partner is None:
            kept.append(row)
        else:
            found[row["path"]] = partner
    return kept, found


def source_kind(row: dict[str, Any]) -> str:
    """``mocap`` or ``Kinect`` (what a row measures; the two are never averaged together)."""
    return "mocap" if is_mocap(row) else "Kinect"


def shown_of(shown: int, total: int, what: str) -> str:
    """The line under a cut table: how many of how many are shown."""
    return f"{shown} of {total} {what} shown." if shown < total else f"All {total} {what} shown."


def worst_table(rows: list[dict[str, Any]]) -> list[str]:
    """The WORST_ROWS rows of highest badness, and a line saying how many of all."""
    ranked = sorted(rows, key=lambda r: (-r["badness"], r["item_id"]))
    worst = ranked[:WORST_ROWS]
    lines = [
        shown_of(len(worst), len(ranked), "rows"), "",
        "| item | kind | badness | flags | tracked | dropped | rate Hz | jitter m/s² | bone CV "
        "| swaps | disagree cm | error or notes |",
        "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]  # fmt: skip
    for r in worst:
        disagree = None if r["disagreement_m"] is None else 100 * r["disagreement_m"]
        remark = r["error"] or "; ".join(r["notes"] or [])
        lines.append("| " + " | ".join([
            f"`{_cell(r['item_id'])}`", "" if r.get("error") else source_kind(r),
            _cell(r["badness"], ".2f"), _cell(", ".join(r["flags"])),
            _cell(r["tracked_share"], ".2f"), _cell(r["dropped_frames"]),
            _cell(r.get("rate_hz"), ".0f"), _cell(r["jitter_ms2"], ".1f"),
            _cell(r["bone_cv"], ".3f"), _cell(r["swap_events"]),
            _cell(disagree, ".1f"), _cell(remark)]) + " |")  # fmt: skip
    return lines


def summary_markdown(rows: list[dict[str, Any]], corpus: Path, skipped: list[str],
                     plots: list[Path], base: Path) -> str:  # fmt: skip
    """REPORT.md: counts, the flags histogram, the worst items first, skipped files, plots.
    Companion files (Azure orientation CSVs) are listed apart, not counted as errors."""
    rows, paired = companions(rows)
    kinds = Counter(kind for _, kind in {(r["path"], r["kind"]) for r in rows})
    counts = flag_counts(rows)
    measured = [r for r in rows if not r.get("error")]
    by_kind = Counter(source_kind(r) for r in measured)
    lines = [
        "# Curation report", "",
        f"Corpus `{corpus}`, kinlog {kinlog_version()}, "
        f"{datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}.", "",
        f"- {kinds[SESSION] + kinds[FILE]} items ({kinds[SESSION]} sessions, {kinds[FILE]} "
        f"files) in {len(rows)} rows; {sum(bool(r['flags']) for r in rows)} rows flagged",
        f"- {by_kind['Kinect']} Kinect rows and {by_kind['mocap']} mocap rows measured "
        "(jitter bars differ per kind and scale with the rate; never averaged together)",
        f"- {counts['error']} error rows, {counts['duplicate']} duplicate rows",
        f"- {len(paired)} companion files (Azure orientation CSVs, read with their positions "
        "file; not errors)",
        f"- {len(skipped)} files skipped (no converter reads their suffix)", "",
        "## Flags", "", *flags_table(rows), "",
        "## Worst items first", "",
        f"Badness: {ERROR_WEIGHT:g} for an error, plus one per other flag, plus (1 - tracked "
        "share).", "", *worst_table(rows), "",
    ]  # fmt: skip
    if paired:
        listed = sorted(paired.items())[:WORST_ROWS]
        lines += ["## Companion files", "", shown_of(len(listed), len(paired), "companions"), ""]
        lines += [f"- `{_cell(c)}` belongs to `{_cell(p)}`" for c, p in listed] + [""]
    if skipped:
        shown = [f"- `{_cell(p)}`" for p in skipped[:WORST_ROWS]]
        lines += ["## Skipped files", "", shown_of(len(shown), len(skipped), "skipped files"),
                  "", *shown, ""]  # fmt: skip
    lines += ["## Plots", ""] + [f"![{p.stem}]({p.relative_to(base).as_posix()})" for p in plots]
    return "\n".join(lines) + "\n"


def _save_png(figure: Figure, path: Path) -> Path:
    FigureCanvasAgg(figure)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    return path


def tracked_share_figure(rows: list[dict[str, Any]], path: Path) -> Path:
    """Tracked share of every measured row, sorted, one curve per source kind (Kinect,
    mocap), with the low_tracking threshold; the title counts the rows."""
    figure = Figure(figsize=(7.0, 4.0), layout="constrained")
    axes = figure.add_subplot()
    counts = []
    for kind, color in (("Kinect", "tab:blue"), ("mocap", "tab:green")):
        shares = np.sort([r["tracked_share"] for r in rows if r.get("tracked_share") is not None
                          and not r.get("error") and source_kind(r) == kind])  # fmt: skip
        counts.append(f"{len(shares)} {kind}")
        if len(shares):
            axes.plot(np.arange(1, len(shares) + 1), shares, color=color, label=f"{kind} rows",
                      marker="." if len(shares) < 200 else "")  # fmt: skip
    axes.axhline(LOW_TRACKING, color="tab:red", linestyle="--", label="low_tracking")
    axes.set(xlabel="rows of that kind, sorted", ylabel="tracked share", ylim=(0, 1.02),
             title=f"Tracked share per row ({' and '.join(counts)} rows)")  # fmt: skip
    axes.legend(loc="lower right")
    return _save_png(figure, path)


def flags_figure(rows: list[dict[str, Any]], path: Path) -> Path:
    """Rows per flag; the title counts the rows and how many are flagged."""
    counts = flag_counts(rows)
    flagged = sum(bool(r["flags"]) for r in rows)
    figure = Figure(figsize=(7.0, 4.0), layout="constrained")
    axes = figure.add_subplot()
    axes.barh(list(counts)[::-1], list(counts.values())[::-1], color="tab:orange")
    axes.set(xlabel="rows", title=f"Rows per flag ({flagged} of {len(rows)} rows flagged)")
    return _save_png(figure, path)


def joint_tracking_figure(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """Mean tracked share per Kinect v2 joint over the Kinect rows with per-joint shares
    (mocap rows mapped onto the Kinect layout are left out: never averaged with Kinects)."""
    lists = [r["joint_tracked"] for r in rows if r.get("joint_tracked") is not None
             and not r.get("error") and source_kind(r) == "Kinect"]  # fmt: skip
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
    kept, _ = companions(rows)
    plots = [tracked_share_figure(kept, plots_dir / "tracked_share.png"),
             flags_figure(kept, plots_dir / "flags.png"),
             joint_tracking_figure(kept, plots_dir / "joint_tracking.png")]  # fmt: skip
    text = summary_markdown(rows, corpus, skipped, [p for p in plots if p], report.parent)
    with atomic_path(markdown) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return markdown
