"""The Parquet export of a session: sources, fused stream and diagnostics (see ``kinlog.io``)."""

from __future__ import annotations

from pathlib import Path

from fusion import FusionConfig
from kinlog.io.interchange import fused_outputs
from kinlog.io.outputs import table_to_parquet
from kinlog.session.directory import Session


def export_parquet(
    session: Session, folder: Path, method: str = "default", config: FusionConfig | None = None
) -> dict[str, object]:
    """Write the Parquet export of ``session`` into ``folder``; returns what was written."""
    (folder / "sources").mkdir(parents=True, exist_ok=True)
    written: dict[str, object] = {"sources": {}}
    for spec in session.manifest.sources:
        _, table = session.source(spec.name)
        path = folder / "sources" / f"{spec.name}.parquet"
        table_to_parquet(table, path)
        written["sources"][spec.name] = str(path)  # type: ignore[index]
    plan = session.plan()
    fused, diagnostics = folder / "fused.parquet", folder / "diagnostics.parquet"
    with fused_outputs(session, fused, diagnostics, plan.grid.rate_hz) as outputs:
        for block in session.run(method, config, plan):
            outputs.add_block(block.start, block.arrays[method])
    written |= {"fused": str(fused), "diagnostics": str(diagnostics), "frames": plan.grid.frames}
    return written
