"""kinlog record end to end: a simulated 5-Kinect session with mocap, three methods, to .rrd.

Simulates a 10-minute session (18,001 grid frames) and a 1-minute one, each in a child process,
then records each in a fresh child (default, average and centre, diagnostics and errors against
the mocap) and reports frames/s, peak memory (the child's VmHWM, and its peak anonymous memory,
which leaves out the page cache of the memory-mapped session files) and file size. Baselines,
run in the same child: fusing the same three methods without Rerun (``Session.run``:
``ratio_to_fuse_only`` says what logging adds), and reading what the record reads of the
sources alone (``Session.blocks``, the mocap truth on the grid, and the mocap rows at their own
rate, `mocap_rows`, of which ``mocap_rows_s``) plus sending the recording's own chunks to Rerun
alone (``ratio_to_read_plus_send``, target 1.5x; ``ratio_without_mocap_rows`` leaves the mocap
rows out of the reading, as earlier versions of this leg did). Each leg runs ``--repeat`` times
in its child and its fastest run counts (a loaded machine slows some runs, never speeds one
up); the peak memory is the child's after the fusing and recording legs, before the reading and
sending ones. Each record writes to a path with no file at it (the last run's is removed first,
untimed), as the send leg writes to a new file. Targets: 10 minutes under 30 s and 1 GB, peak
memory within 25 % of the 1-minute one. ``--json`` also gives the uncompressed size per entity
family (``sizes``), what each entity costs.

The figures measured with it, and what they say, are in the README ("Benchmarks").

    python benchmarks/bench_record.py [--minutes 10] [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

SIMULATE = """
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.writer import simulate_session
simulate_session({path!r}, builtin_motion("walk_circle", {seconds}, 0), seed=0)
"""

BEST = """
def best(leg, before=lambda: None):  # each leg {repeat} times in this child: its fastest run
    times = []  # and the last result (a loaded machine slows some runs, never speeds one up)
    for _ in range({repeat}):
        before()  # untimed
        start = time.perf_counter()
        result = leg()
        times.append(time.perf_counter() - start)
    return min(times), result
"""
"""The timing loop of every leg, in a child's code (which imports ``time``)."""

RECORD = """
import json, os, threading, time
def status(key):
    return int(next(l for l in open("/proc/self/status") if l.startswith(key)).split()[1])
anon = [0]
def sample():  # peak anonymous memory: VmHWM minus the mapped session files' page cache
    while True:
        anon[0] = max(anon[0], status("RssAnon"))
        time.sleep(0.01)
threading.Thread(target=sample, daemon=True).start()
from kinlog.evaluate.truth import mocap_truth
from kinlog.record.recorder import RecordOptions, record_session
from kinlog.session.directory import open_session
methods = ("default", "average", "centre")
""" + BEST + """
def fuse_only():
    session = open_session({path!r})
    for _ in session.run(methods, plan=session.plan()):
        pass
def record():
    session = open_session({path!r})
    return record_session(session, {rrd!r}, RecordOptions(methods=methods),
                          truth=mocap_truth(session))
fuse_s, _ = best(fuse_only)
# each record starts with no file at its output, as the send leg starts with a new one:
# renaming over the last run's 190 MB recording cost 0.05-0.3 s here (ext4 writes the new
# file's data back on a rename over an old one)
record_s, summary = best(record, before=lambda: os.path.exists({rrd!r}) and os.remove({rrd!r}))
peak_rss, peak_anon = status("VmHWM"), anon[0]  # record's own peak, before the baselines
# the two legs record pays beside fusion, each alone: reading what it reads of the sources
# (the Kinects onto the grid, the mocap truth on the grid, the mocap rows at their own rate),
# and sending the same data to Rerun (the recording's own chunks, loaded first, sent to a new
# file)
from kinlog.record.recorder import MOCAP_CHUNK_ROWS, mocap_rows
def read_only():
    session = open_session({path!r})
    plan = session.plan()
    for _ in session.blocks(plan):
        pass
    mocap_truth(session)(plan.grid.times())
    start = time.perf_counter()
    for spec in session.manifest.mocap:
        rows = session.source(spec.name)[1].num_rows
        for first in range(0, rows, MOCAP_CHUNK_ROWS):
            mocap_rows(session, spec, first, min(first + MOCAP_CHUNK_ROWS, rows))
    return time.perf_counter() - start
read_s, mocap_s = best(read_only)
import rerun as rr
import rerun.chunk as rrc
chunks = list(rrc.RrdReader({rrd!r}).stream())
sends = []
for _ in range({repeat}):
    rec = rr.RecordingStream("kinlog-bench")
    rec.save({rrd!r} + ".resent")
    start = time.perf_counter()
    rec.send_chunks(chunks)
    rec.flush(timeout_sec=120)
    sends.append(time.perf_counter() - start)
    rec.disconnect()
send_s = min(sends)
del chunks
print(json.dumps({{"frames": summary.frames, "record_s": record_s, "fuse_only_s": fuse_s,
                  "read_only_s": read_s, "mocap_rows_s": mocap_s, "send_only_s": send_s,
                  "bytes": summary.bytes, "sizes": summary.sizes,
                  "peak_rss_mb": peak_rss / 1024, "peak_anon_mb": peak_anon / 1024}}))
"""


def child(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""


def measure(folder: Path, minutes: float, repeat: int) -> dict[str, float]:
    session = folder / f"session_{minutes:g}min"
    child(SIMULATE.format(path=str(session), seconds=minutes * 60))
    code = RECORD.format(path=str(session), rrd=str(folder / "r.rrd"), repeat=repeat)
    out = json.loads(child(code))
    out["frames_per_s"] = out["frames"] / out["record_s"]
    out["ratio_to_fuse_only"] = out["record_s"] / out["fuse_only_s"]
    out["ratio_to_read_plus_send"] = out["record_s"] / (out["read_only_s"] + out["send_only_s"])
    out["ratio_without_mocap_rows"] = out["record_s"] / (
        out["read_only_s"] - out["mocap_rows_s"] + out["send_only_s"]
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3,
                        help="runs of each leg in its child; the fastest counts")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:  # a folder each: --minutes 1 measures twice
        (Path(tmp) / "long").mkdir()
        (Path(tmp) / "short").mkdir()
        long = measure(Path(tmp) / "long", args.minutes, args.repeat)
        short = measure(Path(tmp) / "short", 1.0, args.repeat)
    doc = {
        "machine": platform.machine(),
        "repeat": args.repeat,
        "python": platform.python_version(),
        f"{args.minutes:g}min": long,
        "1min": short,
        "peak_memory_growth": long["peak_rss_mb"] / short["peak_rss_mb"] - 1,
        "peak_anon_growth": long["peak_anon_mb"] / short["peak_anon_mb"] - 1,
    }
    if args.json:
        print(json.dumps(doc, indent=2))
        return
    for name, r in ((f"{args.minutes:g} min", long), ("1 min", short)):
        print(
            f"{name:>7}: {r['frames']} frames in {r['record_s']:.1f} s "
            f"({r['frames_per_s']:.0f} frames/s, {r['ratio_to_fuse_only']:.2f}x fusing "
            f"alone, {r['ratio_to_read_plus_send']:.2f}x reading ({r['read_only_s']:.2f} s, "
            f"{r['mocap_rows_s']:.2f} s of it the mocap rows) plus "
            f"sending ({r['send_only_s']:.2f} s) alone), {r['bytes'] / 1e6:.0f} MB file, peak "
            f"{r['peak_rss_mb']:.0f} MB "
            f"({r['peak_anon_mb']:.0f} MB anonymous)"
        )
    print(
        f"peak memory, {args.minutes:g} min vs 1 min: {100 * doc['peak_memory_growth']:+.0f} % "
        f"(anonymous: {100 * doc['peak_anon_growth']:+.0f} %)"
    )
    print(f"uncompressed MB per entity family, {args.minutes:g} min:")
    for family, size in long["sizes"].items():
        if size > 1e5:
            print(f"  {family:32} {size / 1e6:8.2f}")


if __name__ == "__main__":
    main()
