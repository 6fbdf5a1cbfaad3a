"""Start-up time of the command line and the viewer's importer, against importing numpy and
pyarrow (the floor any kinlog command pays), in the same run.

Each command runs as a fresh process ``--runs`` times, alternating with the baseline so a
machine whose speed drifts affects both; the medians and their ratio are printed.

    python benchmarks/bench_startup.py            # kinlog --help, the importer, the baseline
    python benchmarks/bench_startup.py --json --runs 15
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time

BASELINE = [sys.executable, "-c", "import numpy, pyarrow"]
COMMANDS = {
    "kinlog --help": [sys.executable, "-m", "kinlog.cli", "--help"],
    "kinlog --version": [sys.executable, "-m", "kinlog.cli", "--version"],
    # the viewer asks the importer about every file it opens: a file it declines must be fast
    "rerun-importer-kinlog (declined file)": [
        sys.executable,
        "-m",
        "kinlog.record.importer",
        "not-a-capture.xyz",
    ],
}


def wall(command: list[str]) -> float:
    """Seconds one fresh process of ``command`` takes, output discarded."""
    start = time.perf_counter()
    subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=9)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    for command in (BASELINE, *COMMANDS.values()):  # warm the page cache and .pyc files
        wall(command)
    times: dict[str, list[float]] = {"baseline": [], **{name: [] for name in COMMANDS}}
    for _ in range(args.runs):
        for name, command in COMMANDS.items():
            times["baseline"].append(wall(BASELINE))
            times[name].append(wall(command))
    medians = {name: statistics.median(t) for name, t in times.items()}
    doc = {
        "machine": f"{platform.machine()}, Python {platform.python_version()}",
        "runs": args.runs,
        "baseline_s": round(medians["baseline"], 4),
        **{
            name: {"median_s": round(m, 4), "ratio": round(m / medians["baseline"], 2)}
            for name, m in medians.items()
            if name != "baseline"
        },
    }
    if args.json:
        print(json.dumps(doc, indent=2))
        return
    print(f"baseline (python -c 'import numpy, pyarrow'): {medians['baseline']:.3f} s median")
    for name in COMMANDS:
        print(f"{name}: {medians[name]:.3f} s, {medians[name] / medians['baseline']:.2f}x")


if __name__ == "__main__":
    main()
