"""``kinlog export``: a session for tools without kinlog (Parquet, MCAP, TRC, C3D)."""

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
    method: MethodOption = None,
    config: ConfigOption = None,
    preset: PresetAlias = None,
    json_out: JsonFlag = False,
) -> None:
    """Export a session for tools without kinlog (Parquet, MCAP, TRC, C3D)."""
    from kinlog.io.export import export_parquet
    from kinlog.io.interchange import export_c3d, export_mcap, export_trc
    from kinlog.session.directory import open_session

    if parquet is None and mcap is None and trc is None and c3d is None:
        raise KinlogError("nothing to export: give --parquet DIR, --mcap, --trc or --c3d FILE")
    name = chosen_method(method, preset)
    fusion = fusion_config(config)
    session = open_session(session_dir)
    doc: dict[str, object] = {}
    if parquet is not None:
        doc["parquet"] = export_parquet(session, parquet, name, fusion)
    for kind, path, export in (("mcap", mcap, export_mcap), ("trc", trc, export_trc),
                               ("c3d", c3d, export_c3d)):  # fmt: skip
        if path is not None:
            doc[kind] = export(session, path, name, fusion)
    if json_out:
        emit_json(doc)
    else:
        say(f"exported {session.manifest.name}: " + ", ".join(doc))
