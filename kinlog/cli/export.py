"""``kinlog export``: a session for tools without kinlog (Parquet, MCAP, TRC, C3D)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from fusion import METHOD_NAMES, FusionConfig
from kinlog.cli.support import JsonFlag, reports_errors
from kinlog.config import load_config
from kinlog.errors import KinlogError
from kinlog.io.export import export_parquet
from kinlog.io.interchange import export_c3d, export_mcap, export_trc
from kinlog.session.directory import open_session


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
    preset: Annotated[
        str, typer.Option(help="Fusion method for the fused stream: " + ", ".join(METHOD_NAMES))
    ] = "default",
    config: Annotated[Path | None, typer.Option(help="Fusion config TOML.")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Export a session for tools without kinlog (Parquet, MCAP, TRC, C3D)."""
    session = open_session(session_dir)
    fusion_config = load_config(config) if config else FusionConfig()
    doc: dict[str, object] = {}
    if parquet is not None:
        doc["parquet"] = export_parquet(session, parquet, preset, fusion_config)
    for name, path, export in (("mcap", mcap, export_mcap), ("trc", trc, export_trc),
                               ("c3d", c3d, export_c3d)):  # fmt: skip
        if path is not None:
            doc[name] = export(session, path, preset, fusion_config)
    if not doc:
        raise KinlogError("nothing to export: give --parquet DIR, --mcap, --trc or --c3d FILE")
    if json_out:
        print(json.dumps(doc, indent=2))
    else:
        print(f"exported {session.manifest.name}: " + ", ".join(doc), file=sys.stderr)
