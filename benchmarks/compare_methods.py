"""A fair comparison of the fusion methods on simulated sessions (issue #18).

Simulates the built-in motions and the shared BVH files over a few seeds (``kinlog simulate``,
cached in ``--sessions``), then scores, on the joint-frames every method observed
(``--score common``: a method is never scored where it alone had nothing to fuse):

- every method at its shipped defaults (``FusionConfig()``);
- ``paper`` and ``gated`` at their own tuned q (``q_position``, ``gated_q_accel``), tuned by
  leave-one-motion-out: for each motion the q is the one with the lowest mean error over the
  *other* motions, so no method is scored on the data it was tuned on;
- ``default`` at every fixed ``q_accel`` of the grid (its adaptive q pinned there by
  ``adaptive_q_start = adaptive_q_min = adaptive_q_max = q``; every other rule as shipped), to
  show that the adaptive q is within reach of the best fixed q of each motion, and below every
  fixed q on the mean over motions.

Prints markdown tables (mean 3D error, cm, mean over seeds); ``--json`` writes every number.
Run: ``PYTHONPATH=. python benchmarks/compare_methods.py [--seeds 3] [--duration 10]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from fusion import METHOD_NAMES, FusionConfig

BUILT_IN = ("walk_circle", "spin", "cross_arms", "kick", "punch")
BVH_DIR = Path("/work/shared/data/bvh")
Q_ACCEL_GRID = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 2000.0)
Q_POSITION_GRID = (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
SHIPPED = tuple(m for m in METHOD_NAMES)


def motions() -> list[tuple[str, str]]:
    """(name, kinlog simulate argument) of every motion compared."""
    found = [(m, m) for m in BUILT_IN]
    found += [(p.stem, str(p)) for p in sorted(BVH_DIR.glob("*.bvh"))]
    return found


def simulated(root: Path, motion: str, source: str, seed: int, duration: float) -> Path:
    """The session of ``motion`` at ``seed``, simulated unless already in ``root``."""
    directory = root / f"{motion}-{seed}"
    if not directory.is_dir():
        command = ["kinlog", "simulate", source, "-o", str(directory), "--seed", str(seed)]
        command += ["--duration", str(duration)]
        subprocess.run(command, check=True, capture_output=True)
    return directory


def score(directory: Path, configs: Mapping[str, FusionConfig]) -> dict[str, float]:
    """Mean 3D error (cm) of each method of ``configs`` on the session in ``directory``,
    scored on the joint-frames every method of ``configs`` and ``centre`` observed."""
    from kinlog.evaluate.run import EvalOptions, session_evaluators
    from kinlog.session.directory import open_session

    chosen = {"centre": FusionConfig(), **configs}
    (evaluator,) = session_evaluators([open_session(directory)], EvalOptions(scoring="common"))
    run = evaluator.run(chosen)
    return {m: float(run.methods[m].overall.mean_cm) for m in configs}


def mean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=Path, default=Path("/tmp/kinlog-compare"))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    base = FusionConfig()
    # per motion, per seed: name -> error
    table: dict[str, list[dict[str, float]]] = {}
    for motion, source in motions():
        table[motion] = []
        for seed in range(args.seeds):
            directory = simulated(args.sessions, motion, source, seed, args.duration)
            row = score(directory, {m: base for m in SHIPPED})
            for q in Q_ACCEL_GRID:
                # the preset keeps adaptive_process_noise on: pinning its bounds fixes q
                at_q = dataclasses.replace(
                    base, adaptive_q_start=q, adaptive_q_min=q, adaptive_q_max=q
                )
                gated_q = dataclasses.replace(base, gated_q_accel=q)
                got = score(directory, {"default": at_q, "gated": gated_q})
                row[f"default@q={q:g}"], row[f"gated@q={q:g}"] = got["default"], got["gated"]
            for q in Q_POSITION_GRID:
                got = score(directory, {"paper": dataclasses.replace(base, q_position=q)})
                row[f"paper@q={q:g}"] = got["paper"]
            table[motion].append(row)
            print(f"{motion} seed {seed}: default {row['default']:.2f} cm", file=sys.stderr)
    per_motion = {m: {k: mean([r[k] for r in rows]) for k in rows[0]} for m, rows in table.items()}
    # leave-one-motion-out tuning of paper and gated
    for motion, row in per_motion.items():
        others = [per_motion[o] for o in per_motion if o != motion]
        for method, grid in (("gated", Q_ACCEL_GRID), ("paper", Q_POSITION_GRID)):
            best = min(grid, key=lambda q: mean([o[f"{method}@q={q:g}"] for o in others]))
            row[f"{method} tuned"] = row[f"{method}@q={best:g}"]
            row[f"{method} tuned q"] = best
        fixed = {q: row[f"default@q={q:g}"] for q in Q_ACCEL_GRID}
        row["default best fixed q"] = min(fixed, key=lambda q: fixed[q])
        row["default at best fixed q"] = min(fixed.values())
        gated_best = min(row[f"gated@q={q:g}"] for q in Q_ACCEL_GRID)
        row["gated at own best q"] = gated_best
    columns = [*SHIPPED, "paper tuned", "gated tuned", "default at best fixed q"]
    print("| motion | " + " | ".join(columns) + " |")
    print("|---|" + "---:|" * len(columns))
    for motion, row in per_motion.items():
        print(f"| {motion} | " + " | ".join(f"{row[c]:.2f}" for c in columns) + " |")
    means = {c: mean([row[c] for row in per_motion.values()]) for c in columns}
    print("| **mean** | " + " | ".join(f"{means[c]:.2f}" for c in columns) + " |")
    print()
    print("| motion | default | centre ratio | average ratio | gated own best | ratio | best q |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for motion, row in per_motion.items():
        d = row["default"]
        print(
            f"| {motion} | {d:.2f} | {d / row['centre']:.2f} | {d / row['average']:.2f} | "
            f"{row['gated at own best q']:.2f} | {d / row['gated at own best q']:.2f} | "
            f"{row['default best fixed q']:g} ({row['default at best fixed q']:.2f}) |"
        )
    print()
    print("| fixed q_accel | mean over motions |")
    print("|---:|---:|")
    for q in Q_ACCEL_GRID:
        print(f"| {q:g} | {mean([row[f'default@q={q:g}'] for row in per_motion.values()]):.2f} |")
    print(f"| adaptive (shipped) | {means['default']:.2f} |")
    if args.json:
        args.json.write_text(json.dumps({"per_motion": per_motion, "runs": table}, indent=1))


if __name__ == "__main__":
    main()
