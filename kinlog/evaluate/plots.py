"""The paper's figures from an evaluation, as PNG files (matplotlib, Agg canvas).

Fig. 1: mean error per motion and method, grouped bars. Fig. 2: one joint's x, y and z over
time for each method against the ground truth. Figures are drawn on their own ``Figure`` with
an Agg canvas, never through ``pyplot``, so no global backend is switched and no window opens.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from converters.arrow_file import atomic_path
from kinlog.errors import KinlogError
from kinlog.evaluate.run import Evaluation, Trajectory

DPI = 120


def _save(figure: Figure, path: Path) -> Path:
    """Write ``figure`` as PNG at ``path``, atomically."""
    FigureCanvasAgg(figure)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=DPI)
    return path


def mean_error_figure(evaluation: Evaluation, path: Path) -> Path:
    """Fig. 1: per motion a group of bars, one per method, the mean 3D error over the
    evaluation joints (cm); with several motions a last group gives their mean."""
    groups = {s.name: s.methods for s in evaluation.sessions}
    if len(groups) > 1:
        groups["mean"] = evaluation.methods
    methods = list(evaluation.methods)
    width = 0.8 / len(methods)
    figure = Figure(
        figsize=(max(6.0, 0.4 * len(groups) * len(methods) + 2), 4.5), layout="constrained"
    )
    axes = figure.add_subplot()
    x = np.arange(len(groups))
    for i, method in enumerate(methods):
        means = [g[method].overall.mean_cm for g in groups.values()]
        axes.bar(x + (i - (len(methods) - 1) / 2) * width, means, width, label=method)
    axes.set_xticks(x, list(groups))
    axes.set_ylabel("mean 3D error (cm)")
    axes.set_title("Mean error over the evaluation joints, per motion and method")
    axes.grid(axis="y", alpha=0.3)
    figure.legend(loc="outside lower center", fontsize="small", ncols=min(len(methods), 5))
    return _save(figure, path)


def trajectory_figure(trajectory: Trajectory, session: str, path: Path) -> Path:
    """Fig. 2: the joint's x, y and z (m, global frame) against time, the ground truth in
    black and each method in colour."""
    figure = Figure(figsize=(9.0, 7.5), layout="constrained")
    axes = figure.subplots(3, 1, sharex=True)
    for k, (ax, axis) in enumerate(zip(axes, "xyz", strict=True)):
        ax.plot(
            trajectory.times_s, trajectory.truth[:, k], color="black", lw=2.0, label="ground truth"
        )
        for method, positions in trajectory.methods.items():
            ax.plot(trajectory.times_s, positions[:, k], lw=1.0, label=method)
        ax.set_ylabel(f"{axis} (m)")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{trajectory.joint} in {session}: estimates against ground truth")
    axes[-1].set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(
        handles, labels, loc="outside lower center", fontsize="small", ncols=min(len(labels), 5)
    )
    return _save(figure, path)


def write_figures(evaluation: Evaluation, directory: Path) -> list[Path]:
    """Fig. 1 as ``fig1_mean_error.png`` and, when a trajectory was kept, Fig. 2 as
    ``fig2_<joint>_<session>.png`` in ``directory`` (created)."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise KinlogError(f"{directory}: cannot create the plots folder: {err}") from err
    paths = [mean_error_figure(evaluation, directory / "fig1_mean_error.png")]
    first = evaluation.sessions[0]
    if first.trajectory is not None:
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", first.name)
        name = f"fig2_{first.trajectory.joint}_{safe}.png"
        paths.append(trajectory_figure(first.trajectory, first.name, directory / name))
    return paths
