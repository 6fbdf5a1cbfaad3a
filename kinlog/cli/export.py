"""``kinlog export``: a session for tools without kinlog (Parquet, MCAP, ROS 2 bag, TRC, C3D,
BVH)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from kinlog.cli.support import (
    ConfigOption,
    JsonFlag,
    MethodOption,
    PresetAlias,
    chosen_method,
    emit_json,
    fusion_config,
    reports_errors,
    say,
)
from kinlog.errors import KinlogError


@reports_errors
def export_command(
    session_dir: Annotated[Path, typer.Argument(help="Session directory.")],
    parquet: Annotated[Path | None, typer.Option(help="Folder for the Parquet export.")] = None,
    mcap: Annotated[
        Path | None,
        typer.Option(help="MCAP file: every source and the fused stream, JSON + Foxglove."),
    ] = None,
    trc: Annotated[
        Path | None, typer.Option(help="OpenSim TRC file of the fusion grid (mm).")
    ] = None,
    c3d: Annotated[Path | None, typer.Option(help="C3D file of the fusion grid (mm).")] = None,
    bvh: Annotated[
        Path | None,
        typer.Option(help="BVH file of the fused skeleton (Kinect v2 hierarchy, cm)."),
    ] = None,
    ros2: Annotated[
        Path | None,
        typer.Option(help="ROS 2 bag folder: tf2_msgs/TFMessage and a MarkerArray per frame."),
    ] = None,
    ros2_storage: Annotated[
        str, typer.Option(help="ROS 2 bag storage: sqlite3 (.db3) or mcap.")
    ] = "sqlite3",
    frame: Annotated[
        str,
        typer.Option(
            help="lab: on the floor, y up (TRC, BVH) or z up (C3D, MCAP, ROS 2); "
            "camera: the reference sensor's frame."
        ),
    ] = "lab",
    markers: Annotated[
        str,
        typer.Option(
            help="TRC/C3D names of the fused joints: kinect (the SDK's) or halpe26 "
            "(Pose2Sim's HALPE_26 markers where a Kinect joint has one)."
        ),
    ] = "kinect",
    method: MethodOption = None,
    config: ConfigOption = None,
    preset: PresetAlias = None,
    json_out: JsonFlag = False,
) -> None:
    """Export a session for tools without kinlog (Parquet, MCAP, ROS 2, TRC, C3D, BVH)."""
    from kinlog.io.bvh import export_bvh
    from kinlog.io.export import export_parquet
    from kinlog.io.frames import FRAMES
    from kinlog.io.interchange import MARKER_SETS, export_c3d, export_mcap, export_trc
    from kinlog.io.ros2 import export_ros2
    from kinlog.session.directory import open_session

    targets = {"mcap": (mcap, export_mcap), "ros2": (ros2, export_ros2),
               "trc": (trc, export_trc), "c3d": (c3d, export_c3d),
               "bvh": (bvh, export_bvh)}  # fmt: skip
    if parquet is None and all(path is None for path, _ in targets.values()):
        raise KinlogError(
            "nothing to export: give --parquet DIR, --ros2 DIR, --mcap, --trc, --c3d or --bvh FILE"
        )
    if frame not in FRAMES:
        raise KinlogError(f"--frame must be one of {', '.join(FRAMES)}, not {frame!r}")
    if markers not in MARKER_SETS:
        raise KinlogError(f"--markers must be one of {', '.join(MARKER_SETS)}, not {markers!r}")
    name = chosen_method(method, preset)
    fusion = fusion_config(config)
    session = open_session(session_dir)
    doc: dict[str, object] = {}
    if parquet is not None:
        doc["parquet"] = export_parquet(session, parquet, name, fusion)
    for kind, (path, export) in targets.items():
        if path is not None:
            extra: dict[str, str] = (
                {"markers": markers} if kind in ("trc", "c3d")
                else {"storage": ros2_storage} if kind == "ros2" else {}
            )  # fmt: skip
            doc[kind] = export(session, path, name, fusion, frame=frame, **extra)
    if json_out:
        emit_json(doc)
    else:
        say(f"exported {session.manifest.name}: " + ", ".join(doc))
