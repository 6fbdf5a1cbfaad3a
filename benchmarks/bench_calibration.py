"""Calibration sweep: every built-in motion and the shared BVH files, simulated with
``--no-calibration``, then offsets estimated and every Kinect calibrated; each accepted
sensor compared with ``truth/extrinsics.toml``.

    python benchmarks/bench_calibration.py [--duration 30] [--seeds 0 1]

Prints one line per (motion, seed, sensor) and the totals the issue's bar asks for: the
share of non-reference sensors within 3 degrees and 10 cm, refusals (with reasons), any
accepted sensor over 10 degrees or 20 cm (must be none) and aborted motions (must be none).

Measured (30 s, seeds 0 and 1, 5 sensors over 180 degrees; a loaded 2-core machine, 133 s):
56 non-reference sensors, 19 within 3 degrees and 10 cm, none accepted outside that, 37
refused with a reason, none aborted. Per motion, within / sensors: kick 6/8, punch 7/8,
cross_arms 6/8 (every accepted one under 2.3 degrees and 11 cm; the refusals are the side-on
sensors at +-90 degrees, bootstrap spread over 1 degree); walk_circle 0/8 and spin 0/8 (the
speed correlation gives clock offsets seconds off for constant-speed gait and turning; every
offset candidate is tried and refused: too few agreeing frames, or co-located/ambiguous);
the shared BVH clips 0/16 (0.6 s and 8.9 s of motion: too few inlier frames).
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


if __name__ == "__main__":
    main()
