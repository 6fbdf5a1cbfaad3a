"""Hand a session to pandas users: export Parquet, then analyse it without kinlog.

    python examples/read_export_with_pandas.py SESSION_DIR [EXPORT_DIR]

`kinlog export SESSION --parquet DIR` writes sources/<name>.parquet, fused.parquet and
diagnostics.parquet. This script does that, then reads them with pandas (pip install
pandas): the fused joints as x/y/z columns per joint, and per sensor how often its view of
each joint voted "moved". It works for any skeleton (Kinect v2's 25 joints, the Azure
Kinect's 32): joint names come from the files' metadata.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

import kinlog


def wide_positions(fused: pd.DataFrame, joints: list[str]) -> pd.DataFrame:
    """One row per frame, columns (joint, axis), from the nested J x 3 position lists."""
    xyz = np.stack([np.stack(list(row)) for row in fused["positions"]])  # (frames, joints, 3)
    columns = pd.MultiIndex.from_product([joints, ["x", "y", "z"]])
    return pd.DataFrame(xyz.reshape(len(fused), -1), index=fused["timestamp_ns"], columns=columns)


def named(joints: list[str], *wanted: str) -> list[str]:
    """The joints among ``joints`` spelled like ``wanted`` in any convention (Kinect v2's
    ``WristRight``, the Azure Kinect's ``WRIST_RIGHT``)."""
    key = {j.replace("_", "").lower(): j for j in joints}
    return [key[w.replace("_", "").lower()] for w in wanted if w.replace("_", "").lower() in key]


def main() -> None:
    session_dir = Path(sys.argv[1])
    export_dir = Path(sys.argv[2]) if len(sys.argv) > 2 else session_dir / "parquet"
    kinlog.open_session(session_dir).export(export_dir)
    # From here on only the Parquet files: what a collaborator without kinlog has.
    meta = json.loads(pq.read_schema(export_dir / "fused.parquet").metadata[b"kinlog"])
    joints = meta["skeleton"]["joints"]
    fused = wide_positions(pd.read_parquet(export_dir / "fused.parquet"), joints)
    head = named(joints, "Head")[0]
    print(f"fused: {len(fused)} frames of {len(joints)} joints ({meta['skeleton']['name']})")
    mean = fused[head].to_numpy().mean(axis=0)
    print(f"mean position of {head}: x {mean[0]:.3f}, y {mean[1]:.3f}, z {mean[2]:.3f} m")
    diag_meta = json.loads(pq.read_schema(export_dir / "diagnostics.parquet").metadata[b"kinlog"])
    diag = pd.read_parquet(export_dir / "diagnostics.parquet")
    vote = np.stack([np.stack(list(row)) for row in diag["vote"]])  # (frames, sensors, joints)
    moved = pd.DataFrame((vote == 1).mean(axis=0), index=diag_meta["sensors"], columns=joints)
    print("share of frames voting 'moved', per sensor (rows) and joint:")
    shown = named(joints, "SpineBase", "Pelvis", "WristRight", "KneeLeft")
    print(moved[shown].round(3).to_string())


if __name__ == "__main__":
    main()
