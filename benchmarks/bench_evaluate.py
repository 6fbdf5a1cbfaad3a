"""kinlog evaluate's scoring pass on a simulated 5-Kinect session with mocap, three methods.

Simulates a session (10 minutes of ``walk_circle`` unless told) in a child process, then in
a fresh child prepares one `SessionEvaluator` (plan, mocap truth) and times its scoring pass
(`SessionEvaluator.run`: fuse ``default``, ``average`` and ``centre`` in lockstep and score
every frame against the mocap), beside two baselines in the same child: fusing the same
three methods alone (`Session.run`, every block dropped as it comes) and the same pass with
`Session.run`'s background thread off (each block fused, then scored, in turn). Each leg
runs ``--repeat`` times and its fastest run counts. ``ratio_to_fuse_only`` says what
scoring adds on top of fusion; ``speedup`` what overlapping them gives.

    python benchmarks/bench_evaluate.py [--minutes 10] [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

from bench_record import BEST, SIMULATE, child  # the same session, timing loop and runner

MEASURE = """
import json, time
from fusion import FusionConfig
import kinlog.session.directory as directory
from kinlog.evaluate.run import SessionEvaluator
from kinlog.session.directory import open_session
methods = {{m: FusionConfig() for m in ("default", "average", "centre")}}
session = open_session({path!r})
evaluator = SessionEvaluator(session)
plan = evaluator.plan
""" + BEST + """
def fuse_only():
    for _ in session.run(methods, plan=plan):
        pass
best(fuse_only)  # the kernels' cache load, outside every leg
evaluate_s, _ = best(lambda: evaluator.run(methods))
fuse_s, _ = best(fuse_only)
ahead = directory.ahead
directory.ahead = iter  # Session.run without its background thread
sequential_s, _ = best(lambda: evaluator.run(methods))
directory.ahead = ahead
print(json.dumps({{"frames": plan.grid.frames, "evaluate_s": evaluate_s, "fuse_only_s": fuse_s,
                  "sequential_s": sequential_s}}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "session")
        child(SIMULATE.format(path=path, seconds=args.minutes * 60))
        out = json.loads(child(MEASURE.format(path=path, repeat=args.repeat)))
    out |= {
        "machine": platform.machine(),
        "python": platform.python_version(),
        "minutes": args.minutes,
        "frames_per_s": out["frames"] / out["evaluate_s"],
        "ratio_to_fuse_only": out["evaluate_s"] / out["fuse_only_s"],
        "speedup": out["sequential_s"] / out["evaluate_s"],
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(
        f"{args.minutes:g} min ({out['frames']} frames): scoring pass {out['evaluate_s']:.2f} s "
        f"({out['frames_per_s']:.0f} frames/s), {out['ratio_to_fuse_only']:.2f}x fusing alone "
        f"({out['fuse_only_s']:.2f} s); without the background thread "
        f"{out['sequential_s']:.2f} s ({out['speedup']:.2f}x slower)"
    )


if __name__ == "__main__":
    main()
