"""Fuse two Kinects from their capture files, from Python, and look at why it trusted whom.

    python examples/fuse_two_kinects.py [OUT_DIR] [--kinect NAME=FILE --kinect NAME=FILE]

Without --kinect it writes two generated KinectReader CSVs first, so it runs anywhere.
Copy it and point it at your own files (any format `kinlog convert` reads).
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
    session = kinlog.create_session(args.out / "session", kinects)
    report = session.plan().report()
    print(f"grid: {report['grid']['frames']} frames at {report['grid']['rate_hz']:.1f} Hz")
    noise, fused = [], []
    for _, result in session.fuse("default"):
        noise.append(result.noise)  # (sensors, joints) variance each observation got
        fused.append(result.position)
    noise = np.array(noise)
    for s, (name, _) in enumerate(kinects):
        print(f"{name}: median noise {np.nanmedian(noise[:, s]) ** 0.5 * 100:.1f} cm (std)")
    print(f"fused {len(fused)} frames; last SpineBase at {np.round(fused[-1][0], 3)} m")


if __name__ == "__main__":
    main()
