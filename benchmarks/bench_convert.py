"""Converter throughput (MB/s) and peak memory, against baselines in the same process.

Baseline: iterating the same file's lines in Python (open, decode, split into lines), the
floor any text converter pays; the ratio says what parsing and building Arrow adds (for the
binary formats, C3D, ROS 1 bags and kinlog MCAP, the same byte count read as text lines: a
reference point, not a floor). The bags are written as openni_tracker (a tf message per joint)
and the Azure Kinect ROS driver (a MarkerArray per frame) publish. For the text formats whose
numbers Arrow now parses (NTU, KinectReader CSV, Azure CSV, Motive CSV, BVH) the same file is
also converted the way issue #19 found them: numpy's ``np.fromstring`` parser (copied below)
and, for NTU, KinectReader and Azure CSV, the line path (``fromstring`` columns, ``speedup``
= its time / today's). Each measurement is the best of ``--repeat`` interleaved runs. Peak
memory of converting the large NTU dump is measured in a child process (VmHWM), next to
a child that only imports kinlog, so the difference is what conversion holds.

    python benchmarks/bench_convert.py            # 200 MB NTU dump, 30 MB of each other format
    python benchmarks/bench_convert.py --json --ntu-mb 50 --other-mb 5

Measured with the second line on the shared 2-core Intel Xeon (Python 3.11.7, load 3-4 from
other jobs, so absolute MB/s are low; ratios in one run hold): convert / fromstring MB/s
(x speedup) NTU 40.9 / 12.0 (x3.4), KinectReader CSV 47.2 / 19.5 (x2.4), Azure CSV 46.0 /
22.7 (x2.0), Motive CSV 43.2 / 20.6 (x2.1), BVH 10.7 / 8.7 (x1.2: forward kinematics and
quaternions, not parsing, are now half its time); ratio to the line scan NTU 0.127 (was 0.037),
KinectReader 0.031 (0.013). Peak RSS converting the 50 MB NTU dump 225 MB, a process that
only imports kinlog 78 MB.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from unittest.mock import patch

import numpy as np

from converters import azure_csv, bvh, kinect_csv, ntu
from converters.arrow_file import write_arrow
from converters.base import TextReader, _first_bad_line
from converters.kinlog_mcap import KinlogMcapWriter
from converters.motive_csv import MotiveCsvReader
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


# ---- the np.fromstring parsers Arrow replaced (kinlog commit 4f64b65), for comparison ----


def legacy_parse_numbers(reader: TextReader, lines: list[str], line_of: Callable[[int], int],
                         n_fields: int, sep: str) -> np.ndarray:  # fmt: skip
    """``converters.base.parse_numbers`` before Arrow: numpy's text parser on the joined lines."""
    text = " ".join(lines)
    if sep != " ":
        text = text.replace(sep, " ")
    try:
        values = np.fromstring(text, dtype=np.float64, sep=" ")
    except ValueError:
        values = None
    if values is not None and values.size == n_fields * len(lines):
        values = values.reshape(len(lines), n_fields)
        if np.isfinite(values).all():
            return values
    raise _first_bad_line(reader, lines, line_of, n_fields, sep)


def legacy_motive_values(self: MotiveCsvReader, lines: list[str], numbers: list[int]
                         ) -> np.ndarray:  # fmt: skip
    """``MotiveCsvReader._values`` before Arrow: empty cells spelt ``nan``, numpy's parser."""
    padded = []
    for line, number in zip(lines, numbers, strict=True):
        missing = self.n_fields - 1 - line.count(",")
        if missing < 0:
            raise self.error(
                f"expected {self.n_fields} fields, found {line.count(',') + 1}", number
            )
        padded.append(line + "," * missing + ",nan")
    text = ",".join(padded).replace(",,", ",nan,").replace(",,", ",nan,")
    text = text.replace(",", " ")
    try:
        values = np.fromstring(text, dtype=np.float64, sep=" ")
    except ValueError:
        values = np.empty(0)
    if values.size != (self.n_fields + 1) * len(lines):
        raise self._bad_cell(lines, numbers)
    return values.reshape(len(lines), self.n_fields + 1)[:, : self.n_fields]


@contextmanager
def legacy_parsers() -> Iterator[None]:
    """The text readers as issue #19 measured them: numpy's ``np.fromstring`` parser, and
    NTU, KinectReader and Azure CSV on their line path (their Arrow block paths came later)."""
    with ExitStack() as stack:
        for module in (ntu, kinect_csv, azure_csv, bvh):
            stack.enter_context(patch.object(module, "parse_numbers", legacy_parse_numbers))
        stack.enter_context(patch.object(MotiveCsvReader, "_values", legacy_motive_values))
        stack.enter_context(patch.object(TextReader, "ends_with_newline", lambda self: False))
        stack.enter_context(warnings.catch_warnings())
        warnings.simplefilter("ignore", DeprecationWarning)
        yield


LEGACY = ("ntu_skeleton", "kinect_v2_csv", "azure_kinect_csv", "motive_csv", "bvh")
"""The formats whose parsing moved from ``np.fromstring`` to Arrow."""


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


def write_bvh(path: Path, motion: samples.SampleMotion) -> None:
    """A BVH as motion-capture software writes one: kinlog's Kinect v2 hierarchy (offsets in
    cm, 6 root and 3 x 24 joint channels) and a line of ``%.4f`` values per frame (the root
    following the motion's spine base, smooth joint angles), single spaces between them."""
    from kinlog.io.bvh import CM_PER_M, BvhSkeleton, kinect_v2_tree, median_lengths

    joints, parents = kinect_v2_tree()
    order = [KINECT_V2.joints.index(name) for name in joints]
    points = motion.positions[:, 0, order].astype(np.float64)
    skeleton = BvhSkeleton(median_lengths(points, joints, parents))
    frames = len(points)
    t = np.arange(frames)[:, None] / motion.rate_hz
    phase = np.arange(3 * (len(skeleton.joints) - 1))[None, :]
    angles = 30 * np.sin(2 * np.pi * (0.3 + 0.05 * phase) * t + phase)
    root = np.nan_to_num(points[:, 0]) * CM_PER_M
    values = np.column_stack([root, angles[:, :3], angles])
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(skeleton.hierarchy_text())
        fh.write(f"MOTION\nFrames: {frames}\nFrame Time: {1 / motion.rate_hz:.7f}\n")
        fh.writelines(" ".join(row) + "\n" for row in np.char.mod("%.4f", values).tolist())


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
    "bvh": ("bvh", write_bvh),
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
    parser.add_argument("--repeat", type=int, default=3,
                        help="runs of each measurement, interleaved; the best counts")  # fmt: skip
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        inputs = make_inputs(folder, args.ntu_mb, args.other_mb)
        for name, path in inputs.items():
            mb = path.stat().st_size / 1e6
            out = folder / f"{name}.arrow"
            scan, conv, old = np.inf, np.inf, np.inf
            for _ in range(args.repeat):
                scan = min(scan, line_scan_seconds(path))
                conv = min(conv, convert_seconds(path, out))
                if name in LEGACY:
                    with legacy_parsers():
                        old = min(old, convert_seconds(path, out))
            results[name] = {"mb": round(mb, 1), "convert_mb_s": round(mb / conv, 1),
                             "line_scan_mb_s": round(mb / scan, 1),
                             "ratio_to_line_scan": round(scan / conv, 3)}  # fmt: skip
            if name in LEGACY:
                results[name] |= {"legacy_mb_s": round(mb / old, 1),
                                  "legacy_ratio_to_line_scan": round(scan / old, 3),
                                  "speedup": round(old / conv, 2)}  # fmt: skip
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
    print(f"{'format':22} {'MB':>7} {'convert MB/s':>13} {'line scan MB/s':>15} {'ratio':>6} "
          f"{'fromstring MB/s':>16} {'ratio':>6} {'speedup':>8}")  # fmt: skip
    for name, r in results.items():
        line = (f"{name:22} {r['mb']:7.1f} {r['convert_mb_s']:13.1f} {r['line_scan_mb_s']:15.1f} "
                f"{r['ratio_to_line_scan']:6.3f}")  # fmt: skip
        if "legacy_mb_s" in r:
            line += (f" {r['legacy_mb_s']:16.1f} {r['legacy_ratio_to_line_scan']:6.3f} "
                     f"{r['speedup']:7.2f}x")  # fmt: skip
        print(line)
    print(f"peak RSS converting {results['ntu_skeleton']['mb']:.0f} MB NTU dump: {peak:.0f} MB "
          f"(a process that only imports kinlog: {imports:.0f} MB)")  # fmt: skip


if __name__ == "__main__":
    main()
