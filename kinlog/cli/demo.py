"""``kinlog demo``: the whole pipeline on simulated data, with nothing downloaded.

Five simulated Kinects on a 180-degree arc watch each built-in motion, with mocap as ground
truth (``kinlog.simulate``); every fusion method is evaluated against it (``kinlog.evaluate``)
and the table printed; the first motion is recorded to ``demo.rrd`` with its diagnostics and
the errors of ``default``, ``average`` and ``centre``, to open with ``rerun demo.rrd``.
Seeded, so two runs print the same numbers. The numbers are simulation: they say how the
methods compare under kinlog's sensor model, not how they do on a real rig.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from kinlog.cli.support import JsonFlag, emit_json, reports_errors, say
from kinlog.errors import KinlogError

if TYPE_CHECKING:
    from kinlog.evaluate.run import Evaluation
    from kinlog.record.recorder import RecordSummary

RECORDED_METHODS = ("default", "average", "centre")


def _fresh(directory: Path) -> None:
    """Make room for a simulated session: an earlier one (a manifest and a ``truth/``
    folder, as ``kinlog simulate`` writes) is replaced; anything else is refused."""
    from kinlog.session.manifest import MANIFEST_NAME

    if not directory.exists():
        return
    if not ((directory / MANIFEST_NAME).is_file() and (directory / "truth").is_dir()):
        raise KinlogError(f"{directory} exists and is not an earlier demo session; move it away")
    shutil.rmtree(directory)


def run_demo(
    out: Path, rrd: Path, duration_s: float = 20.0, seed: int = 0
) -> tuple[Evaluation, RecordSummary]:
    """Simulate, evaluate every method, record the first motion; returns both results."""
    from kinlog.evaluate.run import evaluate
    from kinlog.evaluate.truth import mocap_truth
    from kinlog.record.recorder import RecordOptions, record_session
    from kinlog.session.directory import Session, open_session
    from kinlog.simulate.motion import BUILTIN_MOTIONS, builtin_motion
    from kinlog.simulate.writer import simulate_session

    sessions: list[Session] = []
    for name in BUILTIN_MOTIONS:
        directory = out / name
        _fresh(directory)
        simulate_session(directory, builtin_motion(name, duration_s, seed), seed=seed)
        sessions.append(open_session(directory))
        say(f"simulated {name} into {directory}")
    result = evaluate(sessions)
    first = sessions[0]
    recording = record_session(
        first, rrd, RecordOptions(methods=RECORDED_METHODS), truth=mocap_truth(first)
    )
    return result, recording


@reports_errors
def demo_command(
    out: Annotated[Path, typer.Option("-o", "--out", help="Folder for the simulated sessions.")] = (
        Path("kinlog-demo")
    ),
    rrd: Annotated[Path, typer.Option(help="The recording to write.")] = Path("demo.rrd"),
    duration: Annotated[float, typer.Option(help="Seconds of each motion.")] = 20.0,
    seed: Annotated[int, typer.Option(help="Seed of motions and sensors.")] = 0,
    json_out: JsonFlag = False,
) -> None:
    """Simulate 5 Kinects watching each built-in motion, evaluate every method against the
    mocap, print the table, and write demo.rrd."""
    result, recording = run_demo(out, rrd, duration, seed)
    if json_out:
        emit_json(result.to_dict())
    else:
        print(result.to_markdown())
    say(
        f"wrote {recording.path} ({recording.bytes / 1e6:.1f} MB, {recording.frames} frames "
        f"of {result.sessions[0].name}): open it with rerun {recording.path}"
    )
