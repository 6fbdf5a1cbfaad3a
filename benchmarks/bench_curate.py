"""Curation throughput (items per minute) on a local Dask cluster of 1 and of 2 workers.

A generated corpus of raw files (NTU, KinectReader CSV, Azure CSV in turn) and two-Kinect
sessions, each capture ``--seconds`` long at 30 Hz, is curated from scratch ``--repeat`` times
per worker count on one cluster, in the same process run, and the fastest run counts (other
work on the machine only ever slows a run down). Cluster start-up and the workers' first
import of kinlog are timed apart (``startup_s``), as a long run pays them once; the
items-per-minute figure covers the rest of ``kinlog.curate.curate``: discovery, every task,
and writing the report. The client and scheduler share the machine with the workers, so on 2
CPUs the 2-worker run cannot reach 2x; the 1-minute load average before the runs is printed.

    python benchmarks/bench_curate.py                 # 40 items (30 files, 10 sessions), 120 s each
    python benchmarks/bench_curate.py --items 80 --seconds 30 --repeat 1 --json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from distributed import Client

from kinlog.curate.cluster import dask_client
from kinlog.curate.run import curate
from kinlog.session.directory import create_session
from kinlog.simulate.samples import wave_motion, write_azure_csv, write_kinect_csv, write_ntu

WRITERS = {".skeleton": write_ntu, ".csv": write_kinect_csv, "_azure.csv": write_azure_csv}
SESSION_EVERY = 4  # one item in four is a session


def build_corpus(root: Path, items: int, frames: int) -> Path:
    """``items`` items under ``root/corpus``: every SESSION_EVERY-th a two-Kinect session
    (its inputs outside the corpus), the others raw files of the three writers in turn."""
    corpus, inputs = root / "corpus", root / "inputs"
    inputs.mkdir(parents=True)
    for i in range(items):
        motion = wave_motion(frames, n_bodies=1 + i % 2, seed=i)
        if i % SESSION_EVERY == SESSION_EVERY - 1:
            kinects = []
            for k in range(2):
                path = inputs / f"{i}_{k}.csv"
                write_kinect_csv(path, wave_motion(frames, seed=i, noise_seed=k))
                kinects.append((f"k{k}", path))
            create_session(corpus / "sessions" / f"s{i:04d}", kinects)
            continue
        suffix, write = list(WRITERS.items())[i % len(WRITERS)]
        (corpus / "files").mkdir(parents=True, exist_ok=True)
        write(corpus / "files" / f"{i:04d}{suffix}", motion)
    return corpus


def warm(client: Client) -> None:
    """Import kinlog's curation on every worker, as the first task of a long run would."""
    client.run(__import__, "kinlog.curate")


def run(corpus: Path, workers: int, out: Path, repeat: int) -> dict[str, float]:
    """Curate ``corpus`` from scratch ``repeat`` times on ``workers`` local workers; the
    fastest run."""
    start = time.perf_counter()
    with dask_client(workers=workers) as client:
        warm(client)
        startup = time.perf_counter() - start
        results = [curate(corpus, out / f"report_{workers}_{i}.parquet", client)
                   for i in range(repeat)]  # fmt: skip
    best = min(results, key=lambda r: r.seconds)
    return {"workers": workers, "items": best.items, "rows": best.rows,
            "errors": best.errors, "startup_s": round(startup, 2),
            "seconds": round(best.seconds, 2),
            "all_seconds": [round(r.seconds, 2) for r in results],
            "items_per_min": round(best.items / (best.seconds / 60.0), 1)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--items", type=int, default=40)
    parser.add_argument("--seconds", type=float, default=120.0, help="Length of each capture.")
    parser.add_argument("--repeat", type=int, default=3, help="Runs per worker count (best).")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    load = os.getloadavg()[0]  # other work on the machine skews the 2-worker run most
    with tempfile.TemporaryDirectory(prefix="bench_curate_") as tmp:
        root = Path(tmp)
        build = time.perf_counter()
        corpus = build_corpus(root, args.items, round(30 * args.seconds))
        build_s = time.perf_counter() - build
        results = [run(corpus, workers, root, args.repeat) for workers in (1, 2)]
    ratio = results[1]["items_per_min"] / results[0]["items_per_min"]
    doc = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
                      f"{platform.python_version()}", "load_avg_1min_before": round(load, 2),
           "corpus": {"items": args.items, "capture_s": args.seconds,
                      "build_s": round(build_s, 1)},
           "runs": results, "speedup_2_over_1": round(ratio, 2)}  # fmt: skip
    if args.json:
        print(json.dumps(doc, indent=2))
        return
    print(
        f"{doc['machine']} (load {load:.2f} before); corpus of {args.items} items, "
        f"{args.seconds:g} s captures"
    )
    for r in results:
        print(
            f"  {r['workers']} worker(s): {r['items_per_min']:8.1f} items/min "
            f"({r['items']} items in {r['seconds']:.2f} s, best of {r['all_seconds']}; "
            f"start-up {r['startup_s']:.2f} s)"
        )
    print(f"  2 workers / 1 worker: {ratio:.2f}x")


if __name__ == "__main__":
    main()
