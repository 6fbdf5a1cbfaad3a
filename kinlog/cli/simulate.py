"""``kinlog simulate``: a simulated session from a built-in motion or a BVH file."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from kinlog.cli.support import JsonFlag, emit_json, reports_errors, say
from kinlog.simulate.motion import BUILTIN_MOTIONS, load_motion
from kinlog.simulate.sensor import SensorModel, load_model

_MOTION_HELP = "A built-in motion (" + "; ".join(
    f"{name}: {(fn.__doc__ or '').split(',')[0].lower()}" for name, fn in BUILTIN_MOTIONS.items()
) + ") or a BVH file."  # fmt: skip


@reports_errors
def simulate_command(
    motion: Annotated[str, typer.Argument(help=_MOTION_HELP, show_default=False)],
    output: Annotated[Path, typer.Option("-o", "--output", help="New session directory.")],
    sensors: Annotated[int, typer.Option(help="Kinects on the arc.", min=1)] = 5,
    arc: Annotated[float, typer.Option(help="Arc the Kinects span, degrees.")] = 180.0,
    radius: Annotated[float, typer.Option(help="Kinects' distance from the centre, m.")] = 3.0,
    height: Annotated[float, typer.Option(help="Height of the Kinects, m.")] = 1.3,
    seed: Annotated[int, typer.Option(help="Seed of every random draw.")] = 0,
    no_calibration: Annotated[bool, typer.Option(
        "--no-calibration", metavar="",
        help="Identity transforms and zero offsets in the manifest (the "
        "truth only in truth/), to exercise calibration and offset estimation.")] = False,
    duration: Annotated[float | None, typer.Option(
        help="Seconds of a built-in motion (default 20); trims a BVH file.")] = None,
    units: Annotated[str | None, typer.Option(
        help="BVH units: m, cm, mm, inch, cmu or metres per unit (default: from stature).")] = None,
    mapping: Annotated[Path | None, typer.Option(
        help="BVH joint mapping TOML: KinectJoint = \"BvhJoint\" (or a list, averaged).")] = None,
    model: Annotated[Path | None, typer.Option(
        "--model", help="Sensor model TOML (SensorModel fields) instead of the defaults.")] = None,
    off: Annotated[list[str] | None, typer.Option(
        "--off", help="Switch a failure model off (repeat): " + ", ".join(SensorModel.switches())
        + ".")] = None,
    json_out: JsonFlag = False,
) -> None:  # fmt: skip
    """Simulate Kinects on an arc watching a motion, and write a session with mocap truth."""
    from kinlog.simulate.rig import Rig
    from kinlog.simulate.writer import MOCAP, simulate_session

    started = time.perf_counter()
    sensor_model = (load_model(model) if model else SensorModel()).without(*(off or []))
    rig = Rig(sensors, arc, radius, height)
    true_motion = load_motion(motion, duration, seed, units, mapping)
    summary = simulate_session(output, true_motion, rig, sensor_model, seed, not no_calibration)
    summary["seconds"] = round(time.perf_counter() - started, 3)
    if json_out:
        emit_json(summary)
        return
    kinects = [s for n, s in summary["sources"].items() if n != MOCAP]
    shares = {k: sum(s[k] for s in kinects) / len(kinects)
              for k in ("inferred_joints", "swapped_frames", "lost_frames")}  # fmt: skip
    say(f"simulated {true_motion.name} ({true_motion.duration_s:.1f} s) seen by {len(kinects)} "
          f"Kinects into {output} in {summary['seconds']:.1f} s: inferred joints "
          f"{100 * shares['inferred_joints']:.1f} %, swapped frames "
          f"{100 * shares['swapped_frames']:.1f} %, lost frames "
          f"{100 * shares['lost_frames']:.1f} %")  # fmt: skip
    for note in true_motion.notes:  # how a BVH file was read: rig family, units, frames
        say(f"  {note}")
