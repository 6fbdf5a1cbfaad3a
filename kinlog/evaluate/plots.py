"""The paper's figures from an evaluation, as PNG files (matplotlib, Agg canvas).

Fig. 1: mean error per motion and method, grouped bars with std whiskers, at one column
width (`COLUMN_WIDTH_IN`) whatever the number of motions; when one method is far worse the
axis is clipped above the others and the clipped bars are annotated with their value, so
the close methods stay readable. Fig. 2: one joint's x, y and z over time for a few methods
(`FIG2_METHODS` by default) against the ground truth, in the session's global frame, with an
error panel below; where no sensor observed the joint (the filter only predicted) the
estimates are dashed. Figures are drawn on their own ``Figure`` with an Agg canvas, never
through ``pyplot``, so no global backend is switched and no window opens.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from converters.arrow_file import atomic_path
from kinlog.errors import KinlogError
from kinlog.evaluate.run import Evaluation, Trajectory

DPI = 150
COLUMN_WIDTH_IN = 7.0
"""Width of both figures, inches: a two-column paper's full text width."""
OUTLIER_RATIO = 2.5
"""A bar more than this many times the median bar is an outlier: the axis is clipped
above the others and the bar annotated with its value."""
FIG2_METHODS = ("default", "average", "centre", "smoothed")
"""Fig. 2's methods unless told otherwise (those evaluated, in this order): the filter
against the simple baselines; every method on one axis is a tangle."""
TRUTH_STYLE = {"color": "black", "lw": 1.6}


def _save(figure: Figure, path: Path) -> Path:
    """Write ``figure`` as PNG at ``path``, atomically."""
    FigureCanvasAgg(figure)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=DPI)
    return path


def axis_limit(tops: np.ndarray, means: np.ndarray) -> tuple[float, bool]:
    """The y limit of Fig. 1 and whether it clips: above every bar (mean + std, ``tops``)
    unless some mean is an outlier (over `OUTLIER_RATIO` x the median mean), then above
    the others only."""
    finite = np.isfinite(means)
    if not finite.any():
        return 1.0, False
    median = float(np.median(means[finite]))
    outlier = finite & (means > OUTLIER_RATIO * max(median, 1e-9))
    keep = finite & ~outlier
    top = np.nanmax(np.where(keep, tops, np.nan)) if keep.any() else np.nanmax(tops)
    return 1.15 * float(top), bool(outlier.any())


def mean_error_figure(evaluation: Evaluation, path: Path) -> Path:
    """Fig. 1: per motion a group of bars, one per method, the mean 3D error over the
    evaluation joints (cm) with its std as a whisker; with several motions a last group
    gives their mean."""
    groups = {s.name: s.methods for s in evaluation.sessions}
    if len(groups) > 1:
        groups["mean of motions"] = evaluation.methods
    methods = list(evaluation.methods)
    means = np.array([[g[m].overall.mean_cm for m in methods] for g in groups.values()])
    stds = np.array([[g[m].overall.std_cm for m in methods] for g in groups.values()])
    limit, clipped = axis_limit(means + np.nan_to_num(stds), means)
    figure = Figure(figsize=(COLUMN_WIDTH_IN, 3.4), layout="constrained")
    axes = figure.add_subplot()
    width = 0.84 / len(methods)
    x = np.arange(len(groups))
    colors = [f"C{i % 10}" for i in range(len(methods))]
    for i, method in enumerate(methods):
        offset = x + (i - (len(methods) - 1) / 2) * width
        whiskers = {"elinewidth": 0.7, "capsize": 1.5, "alpha": 0.8}
        axes.bar(offset, np.minimum(means[:, i], limit), width, color=colors[i], label=method,
                 yerr=stds[:, i], error_kw=whiskers)  # fmt: skip
        for k in np.flatnonzero(means[:, i] > limit):
            axes.annotate(
                f"{means[k, i]:.0f}", (offset[k], limit), xytext=(0, -2),
                textcoords="offset points", ha="center", va="top", fontsize=6,
                rotation=90, color="white", fontweight="bold",
            )  # fmt: skip
    axes.set_ylim(0, limit)
    axes.set_xticks(x, list(groups), fontsize=8, rotation=20 if len(groups) > 4 else 0)
    axes.set_xlim(-0.5, len(groups) - 0.5)
    axes.set_ylabel("mean 3D error (cm)", fontsize=8)
    axes.tick_params(axis="y", labelsize=8)
    joints = len(next(iter(evaluation.methods.values())).per_joint) if methods else 0
    title = f"Mean error over {joints} joints, {len(evaluation.sessions)} motions x " + (
        f"{len(methods)} methods (whiskers: std)"
    )
    if clipped:
        title += f"; axis clipped at {limit:.0f} cm, clipped bars labelled"
    axes.set_title(title, fontsize=8)
    axes.grid(axis="y", alpha=0.3)
    figure.legend(loc="outside lower center", fontsize=7, ncols=min(len(methods), 5),
                  frameon=False)  # fmt: skip
    return _save(figure, path)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges where ``mask`` is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def trajectory_figure(
    trajectory: Trajectory,
    session: str,
    path: Path,
    methods: Sequence[str] | None = None,
    observed: np.ndarray | None = None,
    frame: str = "session global frame (the reference camera's)",
) -> Path:
    """Fig. 2: the joint's x, y and z (m, in ``frame``) against time, the ground truth in
    black and each of ``methods`` (default `FIG2_METHODS` among those evaluated) in colour,
    dashed where ``observed`` ((frames,) bool: some sensor saw the joint) is False; a last
    panel gives each method's 3D error (cm)."""
    chosen = [m for m in (methods or FIG2_METHODS) if m in trajectory.methods]
    if not chosen:
        chosen = list(trajectory.methods)[:4]
    figure = Figure(figsize=(COLUMN_WIDTH_IN, 7.0), layout="constrained")
    axes = figure.subplots(4, 1, sharex=True, height_ratios=[1, 1, 1, 1.1])
    t = trajectory.times_s
    predicted = None if observed is None else ~np.asarray(observed, bool)
    for k, (ax, axis) in enumerate(zip(axes[:3], "xyz", strict=True)):
        ax.plot(t, trajectory.truth[:, k], label="ground truth (mocap)", **TRUTH_STYLE)
        for i, method in enumerate(chosen):
            _plot_method(ax, t, trajectory.methods[method][:, k], f"C{i}", method, predicted)
        ax.set_ylabel(f"{axis} (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    error_ax = axes[3]
    for i, method in enumerate(chosen):
        error = 100 * np.linalg.norm(trajectory.methods[method] - trajectory.truth, axis=1)
        _plot_method(error_ax, t, error, f"C{i}", method, predicted)
    error_ax.set_ylabel("3D error (cm)", fontsize=8)
    error_ax.set_ylim(bottom=0)
    error_ax.tick_params(labelsize=7)
    error_ax.grid(alpha=0.3)
    if predicted is not None:
        for start, stop in _runs(predicted):
            for ax in axes:
                ax.axvspan(t[start], t[min(stop, len(t) - 1)], color="0.85", lw=0, zorder=0)
    axes[0].set_title(
        f"{trajectory.joint} in {session}: estimates against ground truth; axes in the {frame}",
        fontsize=8,
    )
    axes[-1].set_xlabel("time (s)", fontsize=8)
    handles, labels = axes[0].get_legend_handles_labels()
    if predicted is not None and predicted.any():
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color="0.3", ls="--", lw=1.0))
        labels.append("prediction only (no sensor saw the joint; shaded)")
    figure.legend(handles, labels, loc="outside lower center", fontsize=7,
                  ncols=min(len(labels), 3), frameon=False)  # fmt: skip
    return _save(figure, path)


def _plot_method(
    ax: object,
    t: np.ndarray,
    values: np.ndarray,
    color: str,
    label: str,
    predicted: np.ndarray | None,
) -> None:
    """One method's line: solid where observed, dashed where only predicted."""
    if predicted is None or not predicted.any():
        ax.plot(t, values, lw=0.9, color=color, label=label)  # type: ignore[attr-defined]
        return
    # the dashed piece reaches the observed samples on both sides, so the pieces meet
    after, before = np.roll(predicted, 1), np.roll(predicted, -1)
    after[0] = before[-1] = False
    solid = np.where(~predicted, values, np.nan)
    dashed = np.where(predicted | after | before, values, np.nan)
    ax.plot(t, solid, lw=0.9, color=color, label=label)  # type: ignore[attr-defined]
    ax.plot(t, dashed, lw=0.9, color=color, ls="--")  # type: ignore[attr-defined]


def write_figures(
    evaluation: Evaluation, directory: Path, methods: Sequence[str] | None = None
) -> list[Path]:
    """Fig. 1 as ``fig1_mean_error.png`` and, when a trajectory was kept, Fig. 2 as
    ``fig2_<joint>_<session>.png`` in ``directory`` (created); ``methods`` picks Fig. 2's.
    Fig. 2 dashes prediction-only stretches when the trajectory carries ``observed``."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise KinlogError(f"{directory}: cannot create the plots folder: {err}") from err
    paths = [mean_error_figure(evaluation, directory / "fig1_mean_error.png")]
    first = evaluation.sessions[0]
    if first.trajectory is not None:
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", first.name)
        name = f"fig2_{first.trajectory.joint}_{safe}.png"
        observed = getattr(first.trajectory, "observed", None)
        paths.append(
            trajectory_figure(
                first.trajectory, first.name, directory / name, methods, observed=observed
            )
        )
    return paths
