"""Editing an existing session: add a source (a Kinect, an Azure Kinect or mocap), remove one.

Both edits are atomic: the session directory is as it was unless the whole edit succeeded.

- :func:`add_source` converts the new file into a hidden staging folder inside the session
  (same file system, so the final move is a rename), checks it against the session (a new
  name and file name; an Azure source must hold the Azure Kinect skeleton; a new Kinect must
  fuse with the others, see ``fusion_model``), moves ``<name>.arrow`` into place and then
  saves the manifest (written atomically). If saving fails, the new file is removed again.
  The new source starts uncalibrated (``to_global`` identity) with clock offset 0:
  run ``kinlog calibrate`` and ``kinlog sync --estimate-offsets`` for a new Kinect.
- :func:`remove_source` drops a source from the manifest (saved first, so the session stays
  valid whatever happens next) and then deletes its Arrow file. The reference Kinect can only
  go when a new reference is named, and the last Kinect never; with a new reference every
  ``to_global`` is re-expressed in its frame (``inv(T_new) @ T``), so the calibration holds.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from converters.skeletons import AZURE_KINECT, get_model
from kinlog.errors import KinlogError
from kinlog.session.directory import Session, _convert_source, fusion_model, open_session

KINDS = ("kinect", "azure", "mocap")
"""What ``session add`` adds: ``azure`` is a Kinect source that must hold the Azure Kinect
skeleton (so a wrong file is refused instead of fused as a Kinect v2)."""


def _check_name(session: Session, name: str) -> None:
    if not name or name.startswith(".") or "/" in name or os.sep in name:
        raise KinlogError(f"source name {name!r} must be a plain file name")
    if name in [s.name for s in session.manifest.sources]:
        raise KinlogError(f"session {session.manifest.name!r} already has a source {name!r}")
    taken = {s.file for s in session.manifest.sources}
    if f"{name}.arrow" in taken or (session.directory / f"{name}.arrow").exists():
        raise KinlogError(f"{session.directory / (name + '.arrow')}: exists; choose another name")


def add_source(
    directory: str | Path,
    name: str,
    path: Path,
    kind: str = "kinect",
    orientations: Path | None = None,
) -> Session:
    """Convert ``path`` into the session at ``directory`` as source ``name`` of ``kind``
    (``kinect``, ``azure`` or ``mocap``), with an orientation file if given; atomic."""
    if kind not in KINDS:
        raise KinlogError(f"unknown source kind {kind!r}; give one of {', '.join(KINDS)}")
    role = "mocap" if kind == "mocap" else "kinect"
    session = open_session(directory)
    _check_name(session, name)
    staging = Path(tempfile.mkdtemp(prefix=".add-", dir=session.directory))
    final = session.directory / f"{name}.arrow"
    moved = False
    try:
        spec = _convert_source(staging, name, Path(path), role, None, orientations)
        _check_fits(session, spec.skeleton, kind, name)
        os.replace(staging / spec.file, final)
        moved = True
        manifest = replace(session.manifest, sources=(*session.manifest.sources, spec))
        manifest.save(session.directory)
    except BaseException:
        if moved:
            final.unlink(missing_ok=True)
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return open_session(session.directory)


def _check_fits(session: Session, skeleton: str, kind: str, name: str) -> None:
    """Refuse a source the session could not use: an ``azure`` source without the Azure
    skeleton, or a Kinect whose skeleton does not fuse with the others'."""
    if kind == "azure" and skeleton != AZURE_KINECT.name:
        raise KinlogError(
            f"--azure {name}: the file holds skeleton {skeleton!r}, not azure_kinect "
            "(use --kinect for other Kinects)"
        )
    if kind == "mocap":
        return
    models = [session.skeleton_of(s.name) for s in session.manifest.kinects]
    try:
        fusion_model([*models, get_model(skeleton)])
    except KeyError as err:
        raise KinlogError(f"source {name!r}: skeleton {skeleton!r} is no Kinect model") from err


def remove_source(directory: str | Path, name: str, reference: str | None = None) -> Session:
    """Remove source ``name`` from the session at ``directory`` (manifest, then its file).
    Removing the reference Kinect needs ``reference``, the Kinect that takes its place."""
    session = open_session(directory)
    manifest = session.manifest
    spec = manifest.source(name)  # refuses an unknown name, listing none: say which exist
    kinects = [s.name for s in manifest.kinects if s.name != name]
    new_reference = manifest.reference
    if spec.role == "kinect" and not kinects:
        raise KinlogError(f"cannot remove {name!r}: it is the session's last Kinect")
    if reference is not None:
        if reference not in kinects:
            raise KinlogError(
                f"--reference {reference!r} is not one of the remaining Kinects "
                f"({', '.join(kinects)})"
            )
        new_reference = reference
    elif name == manifest.reference:
        raise KinlogError(
            f"cannot remove {name!r}: it is the reference; name the new one with --reference "
            f"(one of {', '.join(kinects)})"
        )
    to_new = np.linalg.inv(manifest.source(new_reference).to_global)
    kept = tuple(replace(s, to_global=to_new @ s.to_global) if new_reference != manifest.reference
                 else s for s in manifest.sources if s.name != name)  # fmt: skip
    replace(manifest, reference=new_reference, sources=kept).save(session.directory)
    (session.directory / spec.file).unlink(missing_ok=True)
    return open_session(session.directory)
