"""Calibration sweep: every built-in motion and the shared BVH files, simulated with
``--no-calibration``, then offsets estimated and every Kinect calibrated; each accepted
sensor compared with ``truth/extrinsics.toml``.

    python benchmarks/bench_calibration.py [--duration 30] [--seeds 0 1] [--motions ...]

Prints one line per (motion, seed, sensor), per motion the sensors within 3 degrees and
10 cm, and the totals the issue's bar asks for: the share of non-reference sensors within
3 degrees and 10 cm, refusals (with reasons), any accepted sensor over 10 degrees or 20 cm
(must be none) and aborted motions (must be none).

Measured (30 s, seeds 0 and 1, 5 sensors over 180 degrees; a loaded 2-core machine, 79 s):
56 non-reference sensors, **49 within 3 degrees and 10 cm (88 %)**, none accepted outside
that (every accepted one within 1 degree and 5 cm), 7 refused with a reason, none aborted.
Per motion, within / sensors: walk_circle 8/8, cross_arms 8/8, kick 8/8, punch 8/8, the
0.6 s CMU sprint 8/8, the 8.9 s PyMO walk 8/8, spin 1/8 (the other 7: "clock shift not
pinned down to a frame": a frame of the spin is a 4 degree turn, and a frame's shift moves
the pose 20 cm). Before this sweep's changes (pose-scanned clock shifts, mirror-aware fits,
the pair graph with its joint refinement, 8 inlier frames instead of 30): 19 of 56, with
walk_circle, spin and both BVH clips 0/8 each.

Other seeds, same settings (seeds 2, 3, 4: 84 sensors, 129 s): 65 within (77 %), 1 accepted
at 2.1 degrees and 10.7 cm (cross_arms seed 2; the old calibration with the true clock
offsets lands at 2.0 degrees and 10.2 cm there: the simulated Kinects' slow per-joint bias
of a standing subject, which no bootstrap sees), none over 10 degrees or 20 cm, 18 refused:
walk_circle seeds 2 and 4 (6 sensors: a lap of the circle later explains the frames within
15 % of the cost, ambiguous), spin (11: ambiguous or not pinned to a frame), one CMU sensor
(7 inlier frames of 16). Seeds 5 to 9 of spin and walk_circle (40 sensors, 88 s):
walk_circle 20/20 (all within 0.35 degrees and 1.2 cm), spin 0/20 (all refused), none
accepted wrong.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from kinlog.errors import KinlogError
from kinlog.session.calibration import calibrate_sensors, calibration_error
from kinlog.session.directory import open_session
from kinlog.simulate.motion import BUILTIN_MOTIONS, builtin_motion, load_motion
from kinlog.simulate.writer import simulate_session

SHARED_BVH = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "bvh"


def sweep_one(directory: Path, motion_name: str, seed: int, duration: float) -> list[dict]:
    """Simulate, estimate offsets, calibrate; one row per non-reference sensor."""
    if motion_name in BUILTIN_MOTIONS:
        motion = builtin_motion(motion_name, duration, seed)
    else:
        motion = load_motion(motion_name)
    simulate_session(directory, motion, seed=seed, calibrated=False)
    session = open_session(directory)
    estimates = session.estimate_offsets()
    session.set_offsets({n: e.offset_ns for n, e in estimates.items()})
    outcomes = calibrate_sensors(session)
    errors = calibration_error(session) or {}
    rows = []
    for name, outcome in outcomes.items():
        err = errors.get(name, {})
        rows.append({"motion": Path(motion_name).stem, "seed": seed, "sensor": name,
                     "status": outcome.status, "reason": outcome.reason,
                     "rotation_deg": err.get("rotation_deg"),
                     "translation_m": err.get("translation_m")})  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--motions", nargs="*", default=None)
    args = parser.parse_args()
    motions = args.motions or [*BUILTIN_MOTIONS, *sorted(str(p) for p in SHARED_BVH.glob("*.bvh"))]
    rows, aborted = [], []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for m in motions:
            for seed in args.seeds:
                try:
                    rows += sweep_one(Path(tmp) / f"{Path(m).stem}-{seed}", m, seed, args.duration)
                except KinlogError as err:
                    aborted.append(f"{m} seed {seed}: {err}")
    for r in rows:
        print(
            f"{r['motion']:<40} {r['seed']} {r['sensor']:<8} {r['status']:<10} "
            f"{r['rotation_deg']!s:>9} deg {r['translation_m']!s:>9} m  {r['reason']}"
        )
    accepted = [r for r in rows if r["status"] == "calibrated"]
    good = [r for r in accepted if r["rotation_deg"] <= 3 and r["translation_m"] <= 0.10]
    bad = [r for r in accepted if r["rotation_deg"] > 10 or r["translation_m"] > 0.20]
    refused = [r for r in rows if r["status"] == "refused"]
    print(
        f"\n{len(rows)} non-reference sensors: {len(good)} within 3 deg and 10 cm "
        f"({100 * len(good) / max(len(rows), 1):.0f} %), {len(accepted) - len(good)} accepted "
        f"outside that, {len(refused)} refused, {len(bad)} accepted over 10 deg or 20 cm; "
        f"{len(aborted)} aborted; {time.perf_counter() - start:.0f} s"
    )
    for line in aborted:
        print("aborted:", line)
    for motion in dict.fromkeys(r["motion"] for r in rows):
        mine = [r for r in rows if r["motion"] == motion]
        within = [r for r in mine if r in good]
        print(f"{motion}: {len(within)}/{len(mine)} within 3 deg and 10 cm")


if __name__ == "__main__":
    main()
