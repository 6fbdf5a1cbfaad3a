"""Grid search of fusion config fields against mocap (``kinlog tune``).

Every combination of the grid's values is evaluated for every method over every session. The
objective is a method's mean 3D error over the evaluation joints (cm), averaged over the
sessions, each weighing the same (a session without any evaluated joint-frame makes the
candidate unrankable: it goes last). Each method is tuned on its own and gets its own best
combination (docs/method.md: "tune each method's q on its own before comparing"). Methods are not
told which fields they read: one that reads none of the grid's keys scores the same for every
combination, the ranking shows the tie, and ties go to the earliest combination in grid order.

With hold-out (``kinlog tune --holdout NAME``), the named sessions take no part in the search:
each method's best combination, chosen on the other sessions, is then scored on the held-out
ones, so the comparison of tuned methods is on data none was tuned on (`holdout_scores`).

Results are one file per method, ``DIR/best_<method>.toml`` (``kinlog.config`` format, a
``[fusion]`` table), each usable as it is by ``kinlog fuse --config`` and read back for every
method at once by ``kinlog evaluate --tuned DIR``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusion import FusionConfig
from kinlog.config import load_config, save_config
from kinlog.errors import KinlogError
from kinlog.evaluate.metrics import json_number
from kinlog.evaluate.run import SessionEvaluator
from kinlog.evaluate.tables import format_cell

GridValue = float | int | bool | str
Grid = dict[str, tuple[GridValue, ...]]
_FIELD_TYPES: dict[str, Any] = typing.get_type_hints(FusionConfig)


def _parse_value(key: str, text: str) -> GridValue:
    """``text`` as a value of config field ``key``: a bool (true/false), an int, a float or a
    name."""
    hint = _FIELD_TYPES[key]
    word = text.strip()
    if hint is bool:
        if word.lower() not in ("true", "false"):
            raise KinlogError(f"--grid {key}: {word!r} is not true or false")
        return word.lower() == "true"
    if hint in (float, int):
        try:
            return hint(word)
        except ValueError:
            kind = "a whole number" if hint is int else "a number"
            raise KinlogError(f"--grid {key}: {word!r} is not {kind}") from None
    return word


def parse_grid(specs: Sequence[str], base: FusionConfig | None = None) -> Grid:
    """``KEY=V1,V2,...`` specs as a grid: keys checked against the `FusionConfig` fields, values
    parsed by the field's type, and each value checked on ``base`` (range errors now, not after
    an hour of fusion)."""
    base = base or FusionConfig()
    grid: Grid = {}
    for spec in specs:
        key, sep, values = (part.strip() for part in spec.partition("="))
        if not sep or not key or not values:
            raise KinlogError(f"--grid takes KEY=V1,V2,..., got {spec!r}")
        if key not in _FIELD_TYPES:
            raise KinlogError(
                f"--grid: unknown fusion config key {key!r}; known: {', '.join(_FIELD_TYPES)}"
            )
        if key in grid:
            raise KinlogError(f"--grid: key {key!r} given twice")
        parsed = tuple(dict.fromkeys(_parse_value(key, v) for v in values.split(",")))
        for value in parsed:
            changed: dict[str, Any] = {key: value}
            dataclasses.replace(base, **changed)  # FusionError if out of range
        grid[key] = parsed
    if not grid:
        raise KinlogError("give at least one --grid KEY=V1,V2,...")
    return grid


def grid_configs(base: FusionConfig, grid: Grid) -> list[tuple[dict[str, GridValue], FusionConfig]]:
    """Every combination of the grid's values, in grid order, with ``base`` supplying the rest."""
    keys = list(grid)
    combos: list[dict[str, Any]] = [
        dict(zip(keys, values, strict=True)) for values in itertools.product(*grid.values())
    ]
    return [(combo, dataclasses.replace(base, **combo)) for combo in combos]


@dataclass(frozen=True)
class Candidate:
    """One grid combination's score for one method."""

    values: dict[str, GridValue]
    config: FusionConfig
    mean_cm: float  # the objective
    per_session_cm: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, NaN as null."""
        return {
            "values": self.values,
            "mean_cm": json_number(self.mean_cm),
            "per_session_cm": {s: json_number(v) for s, v in self.per_session_cm.items()},
        }


@dataclass(frozen=True)
class TuneResult:
    """Per method, every candidate ranked best first."""

    grid: Grid
    rankings: dict[str, list[Candidate]]

    def best(self, method: str) -> Candidate:
        """The winning candidate of ``method``."""
        return self.rankings[method][0]

    def to_dict(self, files: Mapping[str, Path]) -> dict[str, Any]:
        """The ``kinlog tune --json`` document."""
        return {
            "grid": {k: list(v) for k, v in self.grid.items()},
            "objective": "mean 3D error over the evaluation joints, cm, mean over sessions",
            "methods": {
                m: {
                    "best": self.best(m).values,
                    "mean_cm": json_number(self.best(m).mean_cm),
                    "file": str(files[m]),
                    "ranking": [c.to_dict() for c in ranking],
                }
                for m, ranking in self.rankings.items()
            },
        }

    def to_markdown(self, files: Mapping[str, Path], top: int = 5) -> str:
        """Per method its best config and file, then its ``top`` candidates as a table."""
        keys = list(self.grid)
        parts = []
        for method, ranking in self.rankings.items():
            best = ranking[0]
            chosen = ", ".join(f"{k}={v}" for k, v in best.values.items())
            parts += [
                f"**{method}**: best {format_cell(best.mean_cm, 3)} cm with {chosen} -> "
                f"{files[method]}\n",
                "| rank | " + " | ".join(keys) + " | mean cm |",
                "|---:|" + "---|" * len(keys) + "---:|",
            ]
            for rank, c in enumerate(ranking[:top], start=1):
                cells = " | ".join(str(c.values[k]) for k in keys)
                parts.append(f"| {rank} | {cells} | {format_cell(c.mean_cm, 3)} |")
            parts.append("")
        return "\n".join(parts)


def _rank_key(candidate: Candidate) -> float:
    return candidate.mean_cm if math.isfinite(candidate.mean_cm) else math.inf


def tune(
    evaluators: Sequence[SessionEvaluator],
    methods: Sequence[str],
    grid: Grid,
    base: FusionConfig | None = None,
) -> TuneResult:
    """Evaluate every grid combination for every method over every session (all methods of a
    combination fused in one lockstep pass per session) and rank each method's candidates."""
    scores: dict[str, list[Candidate]] = {m: [] for m in methods}
    for values, config in grid_configs(base or FusionConfig(), grid):
        runs = [e.run({m: config for m in methods}) for e in evaluators]
        for method in methods:
            per_session = {r.name: r.methods[method].overall.mean_cm for r in runs}
            mean = sum(per_session.values()) / len(per_session)
            scores[method].append(Candidate(values, config, mean, per_session))
    # sorted() is stable: equal scores keep grid order, so ties go to the earliest combination.
    return TuneResult(grid, {m: sorted(c, key=_rank_key) for m, c in scores.items()})


def split_holdout(
    evaluators: Sequence[SessionEvaluator], holdout: Sequence[str]
) -> tuple[list[SessionEvaluator], list[SessionEvaluator]]:
    """``evaluators`` split into (tuned on, held out) by session name; `KinlogError` when a
    held-out name is no session's, or when nothing would be left to tune on."""
    names = {e.session.manifest.name for e in evaluators}
    unknown = sorted(set(holdout) - names)
    if unknown:
        known = ", ".join(sorted(names))
        raise KinlogError(f"--holdout {unknown[0]!r} is no session's name; sessions: {known}")
    tuned = [e for e in evaluators if e.session.manifest.name not in holdout]
    held = [e for e in evaluators if e.session.manifest.name in holdout]
    if not tuned:
        raise KinlogError("--holdout leaves no session to tune on")
    return tuned, held


def holdout_scores(
    held: Sequence[SessionEvaluator], result: TuneResult
) -> dict[str, dict[str, float]]:
    """Per method, its best combination's mean 3D error (cm) on each held-out session, and
    their mean under ``"mean"``: one lockstep pass per session, every method with its own best
    config."""
    configs = {m: result.best(m).config for m in result.rankings}
    scores: dict[str, dict[str, float]] = {m: {} for m in configs}
    for evaluator in held:
        run = evaluator.run(configs)
        for method in configs:
            scores[method][run.name] = run.methods[method].overall.mean_cm
    for per_session in scores.values():
        values = list(per_session.values())
        per_session["mean"] = sum(values) / len(values) if values else math.nan
    return scores


def holdout_markdown(scores: Mapping[str, Mapping[str, float]]) -> str:
    """The held-out scores as a table: a row per method, a column per held-out session."""
    sessions = [s for s in next(iter(scores.values())) if s != "mean"]
    lines = [
        "**held out** (each method at its best on the other sessions), mean cm:\n",
        "| method | " + " | ".join(sessions) + " | mean |",
        "|---|" + "---:|" * (len(sessions) + 1),
    ]
    for method, per_session in scores.items():
        cells = " | ".join(format_cell(per_session[s], 3) for s in [*sessions, "mean"])
        lines.append(f"| {method} | {cells} |")
    return "\n".join(lines) + "\n"


def best_config_path(directory: Path, method: str) -> Path:
    """Where ``kinlog tune`` writes, and ``kinlog evaluate --tuned`` reads, a method's best."""
    return directory / f"best_{method}.toml"


def write_best(result: TuneResult, directory: Path) -> dict[str, Path]:
    """Each method's best config as ``DIR/best_<method>.toml``; returns the files."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise KinlogError(f"{directory}: cannot create the output folder: {err}") from err
    files = {m: best_config_path(directory, m) for m in result.rankings}
    for method, path in files.items():
        save_config(result.best(method).config, path)
    return files


def tuned_configs(directory: Path, methods: Sequence[str]) -> dict[str, FusionConfig]:
    """The configs ``kinlog tune`` wrote in ``directory`` for those of ``methods`` it has."""
    if not directory.is_dir():
        raise KinlogError(f"{directory}: no such folder of tuned configs (kinlog tune -o DIR)")
    paths = {m: best_config_path(directory, m) for m in methods}
    return {m: load_config(p) for m, p in paths.items() if p.is_file()}
