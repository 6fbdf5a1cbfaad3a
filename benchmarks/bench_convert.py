"""Converter throughput (MB/s) and peak memory, against a baseline in the same process.

Baseline: iterating the same file's lines in Python (open, decode, split into lines), the
floor any text converter pays; the ratio says what parsing and building Arrow adds (for the
binary formats, C3D, ROS 1 bags and kinlog MCAP, the same byte count read as text lines: a
reference point, not a floor). The bags are written as openni_tracker (a tf message per joint)
and the Azure Kinect ROS driver (a MarkerArray per frame) publish. Peak
memory of converting the large NTU dump is measured in a child process (VmHWM), next to
a child that only imports kinlog, so the difference is what conversion holds.

    python benchmarks/bench_convert.py            # 200 MB NTU dump, 30 MB of each other format
    python benchmarks/bench_convert.py --json --ntu-mb 50 --other-mb 5
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from converters.arrow_file import write_arrow
from converters.kinlog_mcap import KinlogMcapWriter
from converters.registry import open_reader
from converters.skeletons import KINECT_V2
from kinlog.simulate import samples


def line_scan_seconds(path: Path) -> float:
    start = time.perf_counter()
    with open(path, encoding="utf-8", errors="replace") as fh:
        for _ in fh:
            pass
    return time.perf_counter() - start


def convert_seconds(path: Path, out: Path) -> float:
    start = time.perf_counter()
    with open_reader(path) as reader:
        write_arrow(out, reader.schema, reader.batches(), reader.report)
    return time.perf_counter() - start


def child_peak_mb(code: str) -> float:
    """Peak RSS of a fresh Python running ``code``: the child's VmHWM.

    Not ru_maxrss: Linux carries it across fork and exec, so a child would report the
    parent's peak; VmHWM belongs to the child's own address space.
    """
    report = "\nprint(next(l for l in open('/proc/self/status') if l.startswith('VmHWM')))"
    out = subprocess.run([sys.executable, "-c", code + report], check=True,
                         capture_output=True, text=True).stdout  # fmt: skip
    return int(out.split()[-2]) / 1024  # "VmHWM:  123456 kB"


def _as_points(motion: samples.SampleMotion) -> dict[str, np.ndarray]:
    """Body 0's joints as named mocap points (for the marker formats)."""
    return {name: motion.positions[:, 0, j] for j, name in enumerate(KINECT_V2.joints)}


def _write_kinlog_mcap(path: Path, motion: samples.SampleMotion) -> None:
    """A kinlog MCAP of one stream: the motion as a KinectReader CSV, converted, exported."""
    csv = path.with_suffix(".csv")
    samples.write_kinect_csv(csv, motion)
    with open_reader(csv) as reader, KinlogMcapWriter(path) as writer:
        stream = writer.add_stream("kinect", reader.schema)
        for batch in reader.batches():
            writer.write(stream, batch)
    csv.unlink()


# The other formats, each written as one long generated motion (ascending clocks).
WRITERS: dict[str, tuple[str, Callable[[Path, samples.SampleMotion], None]]] = {
    "kinect_v2_csv": ("csv", samples.write_kinect_csv),
    "azure_kinect_csv": ("csv", samples.write_azure_csv),
    "azure_kinect_json": ("json", samples.write_azure_json),
    "motive_csv": ("csv", lambda p, m: samples.write_motive_csv(p, _as_points(m))),
    "c3d": ("c3d", lambda p, m: samples.write_c3d(p, _as_points(m))),
    "ros1_bag_openni_tf": ("bag", lambda p, m: samples.write_ros_bag(p, m, "openni_tf")),
    "ros1_bag_azure_markers": ("bag", lambda p, m: samples.write_ros_bag(p, m, "azure_markers")),
    "kinlog_mcap": ("mcap", _write_kinlog_mcap),
}


def make_inputs(folder: Path, ntu_mb: float, other_mb: float) -> dict[str, Path]:
    """The NTU dump by repetition; the rest sized from a 100-frame sample of each."""
    inputs = {"ntu_skeleton": folder / "big.skeleton"}
    samples.write_large_ntu(inputs["ntu_skeleton"], int(ntu_mb * 1e6))
    for name, (suffix, write) in WRITERS.items():
        path = folder / f"{name}.{suffix}"
        write(path, samples.wave_motion(100))
        frames = int(other_mb * 1e6 / (path.stat().st_size / 100))
        write(path, samples.wave_motion(frames))
        inputs[name] = path
    return inputs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ntu-mb", type=float, default=200.0)
    parser.add_argument("--other-mb", type=float, default=30.0,
                        help="size of each non-NTU input")  # fmt: skip
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        inputs = make_inputs(folder, args.ntu_mb, args.other_mb)
        for name, path in inputs.items():
            mb = path.stat().st_size / 1e6
            scan = line_scan_seconds(path)
            conv = convert_seconds(path, folder / f"{name}.arrow")
            results[name] = {"mb": round(mb, 1), "convert_mb_s": round(mb / conv, 1),
                             "line_scan_mb_s": round(mb / scan, 1),
                             "ratio_to_line_scan": round(scan / conv, 3)}  # fmt: skip
        big = inputs["ntu_skeleton"]
        imports = child_peak_mb("import converters.registry, converters.arrow_file, kinlog")
        peak = child_peak_mb(
            "from converters.registry import open_reader\n"
            "from converters.arrow_file import write_arrow\n"
            f"r = open_reader({str(big)!r})\n"
            f"with r:\n    write_arrow({str(folder / 'peak.arrow')!r}, r.schema, r.batches(), "
            "r.report)\n"
        )
    doc = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
           "python": platform.python_version(), "converters": results,
           "ntu_peak_rss_mb": round(peak, 1), "import_only_rss_mb": round(imports, 1)}  # fmt: skip
    if args.json:
        print(json.dumps(doc, indent=2))
        return
    print(f"{'format':22} {'MB':>7} {'convert MB/s':>13} {'line scan MB/s':>15} {'ratio':>6}")
    for name, r in results.items():
        print(f"{name:22} {r['mb']:7.1f} {r['convert_mb_s']:13.1f} {r['line_scan_mb_s']:15.1f} "
              f"{r['ratio_to_line_scan']:6.2f}")  # fmt: skip
    print(f"peak RSS converting {results['ntu_skeleton']['mb']:.0f} MB NTU dump: {peak:.0f} MB "
          f"(a process that only imports kinlog: {imports:.0f} MB)")  # fmt: skip


if __name__ == "__main__":
    main()
