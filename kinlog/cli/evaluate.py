"""``kinlog evaluate`` and ``kinlog tune``: fusion methods scored against the sessions' mocap.

The logic is in ``kinlog.evaluate`` (resampling, alignment, metrics, tables),
``kinlog.evaluate.tune``
(grid search) and ``kinlog.evaluate.plots`` (figures); these commands parse options and print.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from kinlog.cli.support import (
    BodyOption,
    ConfigOption,
    JsonFlag,
    MethodsOption,
    SmoothAlias,
    emit_json,
    fusion_config,
    progress,
    reports_errors,
    say,
    split_methods,
)
from kinlog.errors import KinlogError
from kinlog.evaluate.scoring import SCORING

if TYPE_CHECKING:
    from kinlog.evaluate.run import EvalOptions

DEFAULT_JOINT = "KneeRight"  # the paper's Fig. 2 joint

SessionsArgument = Annotated[
    list[Path], typer.Argument(help="Session directories with mocap; each is one motion.")
]
MocapOption = Annotated[
    str | None, typer.Option("--mocap", help="Mocap source name (default: the first).")
]
AlignOption = Annotated[
    bool,
    typer.Option(
        "--align",
        metavar="",
        help="Fit one rigid transform (no scale) from the mocap to the --align-to estimate "
        "over all frames, apply it to the mocap for every method, and report it.",
    ),
]
AlignToOption = Annotated[
    str, typer.Option("--align-to", help="Method whose estimate --align fits.")
]
ScoreOption = Annotated[
    str,
    typer.Option(
        "--score",
        help="Joint-frames scored: "
        + "; ".join(f"{name}: {what}" for name, what in SCORING.items())
        + ".",
    ),
]


def _options(
    mocap: str | None,
    align: bool,
    align_to: str,
    body: int | None,
    score: str,
    joint: str | None = None,
) -> EvalOptions:
    from kinlog.evaluate.run import EvalOptions

    if score not in SCORING:
        raise KinlogError(f"--score must be one of {', '.join(SCORING)}, not {score!r}")
    return EvalOptions(
        mocap=mocap,
        align_to=align_to if align else None,
        joint=joint,
        body=body,
        scoring=score,  # type: ignore[arg-type]
    )


@reports_errors
def evaluate_command(
    sessions: SessionsArgument,
    methods: MethodsOption = None,
    config: ConfigOption = None,
    tuned: Annotated[
        Path | None,
        typer.Option(help="Folder of kinlog tune results: each method's best_<method>.toml."),
    ] = None,
    mocap: MocapOption = None,
    align: AlignOption = False,
    align_to: AlignToOption = "default",
    plots: Annotated[
        Path | None, typer.Option(help="Write Fig. 1 and Fig. 2 as PNG into this folder.")
    ] = None,
    joint: Annotated[
        str | None, typer.Option(help=f"Fig. 2's joint (default {DEFAULT_JOINT}).")
    ] = None,
    score: ScoreOption = "observed",
    body: BodyOption = None,
    smooth: SmoothAlias = False,
    json_out: JsonFlag = False,
) -> None:
    """Score fusion methods against mocap: 3D error, RMSE, PCK, jitter, bone-length std."""
    from kinlog.evaluate.plots import write_figures
    from kinlog.evaluate.run import evaluate, method_names
    from kinlog.evaluate.tune import tuned_configs
    from kinlog.session.directory import open_session

    if joint is not None and plots is None:
        raise KinlogError("--joint picks the joint of Fig. 2; give --plots DIR as well")
    names = method_names(split_methods(methods) or None)
    if smooth:  # deprecated: --methods smoothed says the same
        say("kinlog: warning: --smooth is deprecated; add smoothed to --methods")
        if "smoothed" not in names:
            names = (*names, "smoothed")
    configs = tuned_configs(tuned, [*names, align_to]) if tuned else {}
    base = fusion_config(config)
    traced = (joint or DEFAULT_JOINT) if plots else None
    options = _options(mocap, align, align_to, body, score, traced)
    opened = [open_session(d) for d in sessions]
    with progress("evaluating", len(opened), unit="sessions", delay_s=0.5) as update:
        result = evaluate(opened, names, configs, options, base, on_session=update)
    if plots is not None:
        for path in write_figures(result, plots):
            say(f"wrote {path}")
    if json_out:
        emit_json(result.to_dict())
    else:
        print(result.to_markdown())


@reports_errors
def tune_command(
    sessions: SessionsArgument,
    grid: Annotated[
        list[str],
        typer.Option(
            "--grid", help="KEY=V1,V2,... over a fusion config field (repeat for more keys)."
        ),
    ],
    methods: MethodsOption = None,
    config: ConfigOption = None,
    output: Annotated[
        Path, typer.Option("-o", "--output", help="Folder for best_<method>.toml.")
    ] = Path("tuned"),
    mocap: MocapOption = None,
    align: AlignOption = False,
    align_to: AlignToOption = "default",
    score: ScoreOption = "observed",
    body: BodyOption = None,
    top: Annotated[int, typer.Option(help="Candidates shown per method.")] = 5,
    holdout: Annotated[
        list[str] | None,
        typer.Option(
            "--holdout",
            help="Session name (the manifest's) left out of the search and scored with each "
            "method's best from the others (repeat for more).",
        ),
    ] = None,
    json_out: JsonFlag = False,
) -> None:
    """Grid-search fusion config fields against mocap, each method on its own; write each
    method's best config as TOML and print the ranking."""
    import math

    from kinlog.evaluate.metrics import json_number
    from kinlog.evaluate.run import method_names, session_evaluators
    from kinlog.evaluate.tune import (
        holdout_markdown,
        holdout_scores,
        parse_grid,
        split_holdout,
        tune,
        write_best,
    )
    from kinlog.session.directory import open_session

    names = method_names(split_methods(methods) or None)
    base = fusion_config(config)
    parsed = parse_grid(grid, base)
    options = _options(mocap, align, align_to, body, score)
    evaluators = session_evaluators([open_session(d) for d in sessions], options, base)
    tuned_on, held = split_holdout(evaluators, holdout or [])
    combos = math.prod(len(values) for values in parsed.values())
    say(f"tuning {', '.join(names)} over {combos} combinations on {len(tuned_on)} session(s)")
    result = tune(tuned_on, names, parsed, base)
    files = write_best(result, output)
    scores = holdout_scores(held, result) if held else None
    if json_out:
        doc = result.to_dict(files)
        if scores is not None:
            doc["holdout"] = {
                m: {k: json_number(v) for k, v in per.items()} for m, per in scores.items()
            }
        emit_json(doc)
    else:
        print(result.to_markdown(files, top))
        if scores is not None:
            print(holdout_markdown(scores))
