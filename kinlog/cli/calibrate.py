"""``kinlog calibrate``: extrinsics from skeletons, written into the session's manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from kinlog.cli.support import JsonFlag, emit_json, reports_errors, say, stdout


@reports_errors
def calibrate_command(
    session_dir: Annotated[Path, typer.Argument(help="Session directory.")],
    reference: Annotated[
        str | None, typer.Option(help="Reference Kinect (default: the manifest's).")
    ] = None,
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            metavar="",
            help="Replace extrinsics the manifest already has from a calibration or given "
            "ones (default: keep them and report how far the new fit is).",
        ),
    ] = False,
    json_out: JsonFlag = False,
) -> None:
    """Estimate every Kinect's pose relative to the reference from the tracked skeletons.

    Exit 0 when at least one sensor was calibrated (or kept), 1 when none was; refused
    sensors are listed with their reason and left out of fusion."""
    from kinlog.session.calibration import calibrate_sensors
    from kinlog.session.directory import open_session

    session = open_session(session_dir)
    outcomes = calibrate_sensors(session, reference, force=force)
    doc: dict[str, object] = {
        "reference": session.manifest.reference,
        "sensors": {name: o.to_dict() for name, o in outcomes.items()},
        "refused": {n: o.reason for n, o in outcomes.items() if o.status == "refused"},
    }
    ok = not outcomes or any(o.status != "refused" for o in outcomes.values())
    floor = session.estimate_floor() if ok else None
    doc["floor"] = None if floor is None else floor.to_toml()
    if json_out:
        emit_json(doc)
    else:
        for name, o in outcomes.items():
            fit = o.fit
            if o.status == "refused":
                say(f"{name}: refused: {o.reason}")
                continue
            assert fit is not None
            t = fit.to_reference[:3, 3]
            kept = ""
            if o.change is not None:
                kept = (f"; {'kept the existing extrinsics, ' if o.status == 'kept' else ''}"
                        f"new fit {o.change['rotation_deg']:.2f} deg and "
                        f"{100 * o.change['translation_m']:.1f} cm from them")  # fmt: skip
            via = f" via {fit.via}" if fit.via else ""
            stdout.print(
                f"{name} -> {session.manifest.reference}{via}: median residual "
                f"{100 * fit.median_residual_m:.2f} cm over {fit.inliers} of {fit.frames} "
                f"frames ({fit.mirrored} seen from behind, relabelled), rotation "
                f"{fit.rotation_deg:.2f} deg, translation [{t[0]:.3f}, {t[1]:.3f}, "
                f"{t[2]:.3f}] m{kept}"
            )
    if not ok:
        raise typer.Exit(1)
