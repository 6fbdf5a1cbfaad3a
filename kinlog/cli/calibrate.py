"""``kinlog calibrate``: extrinsics from skeletons, written into the session's manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from kinlog.cli.support import JsonFlag, emit_json, reports_errors, stdout


@reports_errors
def calibrate_command(
    session_dir: Annotated[Path, typer.Argument(help="Session directory.")],
    reference: Annotated[
        str | None, typer.Option(help="Reference Kinect (default: the manifest's).")
    ] = None,
    json_out: JsonFlag = False,
) -> None:
    """Estimate every Kinect's pose relative to the reference from the tracked skeletons."""
    from kinlog.session.calibration import calibrate_session
    from kinlog.session.directory import open_session

    session = open_session(session_dir)
    results = calibrate_session(session, reference)
    doc = {
        "reference": session.manifest.reference,
        "sensors": {name: fit.to_dict() for name, fit in results.items()},
    }
    if json_out:
        emit_json(doc)
        return
    for name, fit in results.items():
        t = fit.to_reference[:3, 3]
        stdout.print(
            f"{name} -> {session.manifest.reference}: median residual "
            f"{100 * fit.median_residual_m:.2f} cm over {fit.inliers} of {fit.frames} "
            f"frames ({fit.mirrored} mirrored left out), rotation {fit.rotation_deg:.2f} "
            f"deg, translation [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m"
        )
