"""Fuse two Kinects from their capture files, from Python, and look at why it trusted whom.

    python examples/fuse_two_kinects.py [OUT_DIR] [--kinect NAME=FILE --kinect NAME=FILE]

Without --kinect it writes two generated KinectReader CSVs first, so it runs anywhere.
Copy it and point it at your own files (any format `kinlog convert` reads: Kinect v2 CSV or
NTU dumps, Azure Kinect CSV or JSON, ...); the joints are whatever skeleton the files hold.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import kinlog
from kinlog.simulate.samples import wave_motion, write_kinect_csv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", type=Path, default=Path("fuse-example"))
    parser.add_argument("--kinect", action="append", default=[], help="NAME=FILE")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    kinects = [(n, Path(f)) for n, f in (k.split("=", 1) for k in args.kinect)]
    if not kinects:
        for i in range(2):  # the same motion seen by two sensors with their own noise
            path = args.out / f"kinect{i}.csv"
            write_kinect_csv(path, wave_motion(300, seed=3, noise_seed=i))
            kinects.append((f"kinect{i}", path))
    capture = kinlog.create_session(args.out / "session", kinects)
    grid = capture.sync_report()["grid"]
    print(f"grid: {grid['frames']} frames at {grid['rate_hz']:.1f} Hz")  # type: ignore[index]
    fused = capture.fuse("default", diagnostics=True)
    noise = fused.diagnostics["noise"]  # (frames, sensors, joints): variance each observation got
    for s, name in enumerate(capture.sensors):
        print(f"{name}: median noise {np.nanmedian(noise[:, s]) ** 0.5 * 100:.1f} cm (std)")
    root = fused.joints[0]
    print(
        f"fused {len(fused)} frames of {len(fused.joints)} joints; "
        f"last {root} at {np.round(fused.position[-1, 0], 3)} m"
    )


if __name__ == "__main__":
    main()
