"""The paper's figures: one column width whatever the motions, readable with an outlier,
prediction-only stretches dashed, an error panel."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from kinlog.evaluate.plots import (
    COLUMN_WIDTH_IN,
    DPI,
    _plot_method,
    _runs,
    axis_limit,
    mean_error_figure,
    trajectory_figure,
)
from kinlog.evaluate.run import Trajectory


def fake_evaluation(motions: int, means: dict[str, float]) -> SimpleNamespace:
    """An Evaluation as Fig. 1 reads it: sessions with per-method overall mean and std."""

    def metrics(mean: float) -> SimpleNamespace:
        return SimpleNamespace(overall=SimpleNamespace(mean_cm=mean, std_cm=0.3 * mean),
                               per_joint=dict.fromkeys(range(16)))  # fmt: skip

    def motion(k: int) -> SimpleNamespace:
        return SimpleNamespace(
            name=f"motion{k}", methods={m: metrics(v * (1 + 0.1 * k)) for m, v in means.items()}
        )

    sessions = [motion(k) for k in range(motions)]
    return SimpleNamespace(sessions=sessions, methods={m: metrics(v) for m, v in means.items()})


@pytest.mark.parametrize("motions", [1, 3, 12])
def test_fig1_has_one_column_width_whatever_the_motions(motions: int, tmp_path: Path) -> None:
    evaluation = fake_evaluation(motions, {"default": 2.0, "centre": 3.5, "average": 3.0})
    path = mean_error_figure(evaluation, tmp_path / "f1.png")  # type: ignore[arg-type]
    with Image.open(path) as image:
        assert image.width == pytest.approx(COLUMN_WIDTH_IN * DPI, abs=2)


def test_fig1_clips_the_axis_above_the_close_methods_when_one_is_far_worse() -> None:
    means = np.array([[2.0, 2.5, 3.0, 70.0]])
    limit, clipped = axis_limit(means * 1.3, means)
    assert clipped and 3.0 * 1.3 < limit < 10  # the close ones fill the axis
    limit, clipped = axis_limit(means[:, :3] * 1.3, means[:, :3])
    assert not clipped and limit == pytest.approx(1.15 * 3.9)


def test_fig2_dashes_prediction_only_stretches_and_adds_an_error_panel(tmp_path: Path) -> None:
    assert _runs(np.array([0, 1, 1, 0, 1], bool)) == [(1, 3), (4, 5)]
    axes = Figure().add_subplot()
    predicted = np.zeros(50, bool)
    predicted[20:30] = True
    _plot_method(axes, np.arange(50.0), np.arange(50.0), "C0", "default", predicted)
    solid, dashed = axes.get_lines()
    assert dashed.get_linestyle() == "--" and solid.get_linestyle() == "-"
    # the dashed piece covers the stretch (and meets the solid one at its ends)
    assert np.isfinite(dashed.get_ydata()).sum() == 12
    assert np.isnan(solid.get_ydata()[20:30]).all() and np.isfinite(solid.get_ydata()[30])
    t = np.linspace(0, 2, 50)
    truth = np.stack([np.sin(t), np.cos(t), t], axis=1)
    trajectory = Trajectory("KneeRight", t, truth,
                            {m: truth + 0.01 * k for k, m in enumerate(
                                ["default", "average", "centre", "paper", "gated"])})  # fmt: skip
    path = trajectory_figure(trajectory, "walk", tmp_path / "f2.png", observed=~predicted)
    with Image.open(path) as image:
        assert image.width == pytest.approx(COLUMN_WIDTH_IN * DPI, abs=2)
