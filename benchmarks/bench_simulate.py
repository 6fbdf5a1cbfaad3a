"""Simulator throughput: a long multi-Kinect session of a built-in motion, against a baseline.

Baseline, in the same process: writing the same rows (every Kinect's and the mocap's) with
``write_arrow`` from ready arrays, without the sensor model, so the ratio says what the model
costs on top of the I/O any session writer pays. The motion's generation is timed apart.

    python benchmarks/bench_simulate.py                  # 10 min, 5 Kinects, walk_circle
    python benchmarks/bench_simulate.py --json --minutes 2 --sensors 3 --motion kick
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from converters.arrow_file import write_arrow
from converters.base import DEFAULT_BATCH_ROWS, ConversionReport
from converters.schema import StreamMeta, build_batch, make_schema
from converters.skeletons import KINECT_V2
from kinlog.simulate.motion import BUILTIN_MOTIONS, builtin_motion
from kinlog.simulate.rig import Rig
from kinlog.simulate.writer import simulate_session


def write_rows_seconds(folder: Path, rows: dict[str, int]) -> float:
    """Seconds to write ``rows[name]`` rows of Kinect v2 joints per source, model-free."""
    meta = StreamMeta(KINECT_V2, "kinect_v2_camera", "bench", "bench", "", "bench", 30.0)
    schema = make_schema(meta)
    positions = np.random.default_rng(0).normal(size=(DEFAULT_BATCH_ROWS, 25, 3))
    tracking = np.full((DEFAULT_BATCH_ROWS, 25), 2, dtype=np.uint8)
    start = time.perf_counter()
    for name, n in rows.items():
        batches = (
            build_batch(schema, name, frame=np.arange(k, min(k + DEFAULT_BATCH_ROWS, n)),
                        device_timestamp_ns=np.arange(k, min(k + DEFAULT_BATCH_ROWS, n)),
                        body_id=np.zeros(min(DEFAULT_BATCH_ROWS, n - k), dtype=np.int64),
                        positions=positions[: n - k], tracking_state=tracking[: n - k])
            for k in range(0, n, DEFAULT_BATCH_ROWS)
        )  # fmt: skip
        write_arrow(folder / f"{name}.arrow", schema, batches, ConversionReport(n, n))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--sensors", type=int, default=5)
    parser.add_argument("--motion", choices=sorted(BUILTIN_MOTIONS), default="walk_circle")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    start = time.perf_counter()
    motion = builtin_motion(args.motion, 60 * args.minutes, seed=args.seed)
    motion_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory(prefix="kinlog-bench-") as tmp:
        start = time.perf_counter()
        summary = simulate_session(Path(tmp) / "session", motion, Rig(sensors=args.sensors),
                                   seed=args.seed)  # fmt: skip
        simulate_s = time.perf_counter() - start
        rows = {name: src["rows"] for name, src in summary["sources"].items()}
        baseline_s = write_rows_seconds(Path(tmp), rows)
    grid_frames = summary["sources"]["kinect1"]["frames"]
    figures = {
        "motion": args.motion, "minutes": args.minutes, "sensors": args.sensors,
        "grid_frames": grid_frames, "rows": sum(rows.values()),
        "motion_s": round(motion_s, 3), "simulate_s": round(simulate_s, 3),
        "total_s": round(motion_s + simulate_s, 3),
        "frames_per_s": round(grid_frames / simulate_s, 1),
        "sensor_frames_per_s": round(args.sensors * grid_frames / simulate_s, 1),
        "write_only_s": round(baseline_s, 3), "ratio": round(simulate_s / baseline_s, 2),
        "machine": f"{platform.machine()}, Python {platform.python_version()}",
    }  # fmt: skip
    if args.json:
        print(json.dumps(figures))
        return
    print(f"{args.minutes:g} min of {args.motion}, {args.sensors} Kinects ({grid_frames} frames "
          f"each, {figures['rows']} rows with the mocap):")  # fmt: skip
    print(f"  motion {motion_s:.2f} s, simulate and write {simulate_s:.2f} s "
          f"({figures['frames_per_s']:.0f} frames/s, {figures['sensor_frames_per_s']:.0f} "
          f"sensor frames/s), total {figures['total_s']:.2f} s")  # fmt: skip
    print(f"  baseline, the same rows written without the model: {baseline_s:.2f} s "
          f"(the model costs {figures['ratio']:.1f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
