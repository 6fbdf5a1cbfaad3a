"""The session manifest, ``session.toml``: which sources, which reference, where they stand.

A session is a directory with this manifest and one kinlog Arrow file per source. The
manifest is the one place that holds each source's clock offset (added once, at sync) and its
``to_global`` transform (sensor frame -> the reference's frame, the session's global frame).

Example::

    name = "lab-2026-12-13"
    reference = "kinect1"
    kinlog_version = "0.1.0"

    [[sources]]
    name = "kinect1"
    role = "kinect"
    file = "kinect1.arrow"
    skeleton = "kinect_v2"
    clock_offset_ns = 0
    to_global = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                 [0.0, 0.0, 0.0, 1.0]]

    [[sources]]
    name = "vicon"
    role = "mocap"
    ...
    joint_map = { SpineBase = "Hips", KneeLeft = { LKNE = 0.5, LKNEM = 0.5 } }

**Strict.** Unknown keys are refused with the key's name and the nearest known one (a
misspelt ``clock_ofset_ns`` would otherwise be a silent zero offset). Source names are
safe identifiers (letters, digits, ``_``, ``-``, ``.``; not starting with a dot), since
they become file names of exports; a source ``file`` is a path inside the session folder,
or an absolute path written as such (``inspect`` reports it as outside the session); a
relative path that climbs out (``../x.arrow``) is refused. Clock offsets are bounded
(``|offset| <= MAX_OFFSET_NS``) so no timestamp arithmetic can wrap.

**Versions.** ``manifest_version = 2`` adds, per source, ``transform_source`` (where
``to_global`` came from: ``identity`` a placeholder, ``given`` known extrinsics from
``session create --calibration`` or a simulation's truth, ``calibration`` estimated by
``kinlog calibrate``, ``refused`` a calibration that failed its quality bar, identity kept)
and the optional top-level ``max_gap_s`` (sync's gap bound) and ``[floor]`` (``up``,
``origin``, ``height``, ``source``). A manifest without a version (version 1, before this
change) still opens: ``transform_source`` is inferred (``calibration`` when a calibration
record is present, ``given`` for a non-identity transform, else ``identity``) and the next
save writes version 2.
"""

from __future__ import annotations

import difflib
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomli_w

from converters.arrow_file import atomic_path
from converters.schema import kinlog_version
from kinlog.errors import KinlogError
from kinlog.session.markers import MarkerMapping

MANIFEST_NAME = "session.toml"
Role = Literal["kinect", "mocap"]
# A built-in mapping's name, or fused joint -> mocap point name | {point name: weight}.
JointMap = str | dict[str, str | dict[str, float]]
ROLES: tuple[str, ...] = ("kinect", "mocap")
# A to_global must be a rotation: R^T R = I and det R = +1 to this tolerance.
RIGID_TOLERANCE = 1e-6
MANIFEST_VERSION = 2
# Offsets beyond +-2^60 ns (36 years) are nonsense, and staying there leaves every
# int64 timestamp sum far from wrapping.
MAX_OFFSET_NS = 1 << 60
SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
TRANSFORM_SOURCES = ("identity", "given", "calibration", "refused")
TOP_KEYS = ("name", "reference", "kinlog_version", "manifest_version", "sources", "floor",
            "max_gap_s")  # fmt: skip
SOURCE_KEYS = ("name", "role", "file", "skeleton", "clock_offset_ns", "to_global",
               "transform_source", "joint_map", "calibration")  # fmt: skip
FLOOR_KEYS = ("up", "origin", "height", "source")


def check_keys(doc: dict[str, Any], known: tuple[str, ...], where: str) -> None:
    """Refuse a key not in ``known``, naming it and the nearest known one."""
    for key in doc:
        if key not in known:
            near = difflib.get_close_matches(key, known, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f" (known: {', '.join(known)})"
            raise KinlogError(f"{where}: unknown key {key!r}{hint}")


def check_name(name: str, where: str) -> str:
    """A source name that is safe as a file name: refuses ``../x``, ``/x``, ``a/b``..."""
    if not SAFE_NAME.match(name) or name in (".", ".."):
        raise KinlogError(
            f"{where}: source name {name!r} is not a safe identifier (letters, digits, "
            "'_', '-', '.', not starting with '.', at most 64 characters)"
        )
    return name


def check_file(file: str, where: str) -> str:
    """A source file: relative and inside the session folder, or written absolute."""
    path = Path(file)
    if not file or (not path.is_absolute() and ".." in path.parts):
        raise KinlogError(
            f"{where}: file {file!r} leaves the session folder; give a path inside it or "
            "an absolute path"
        )
    return file


def check_offset(offset: int, where: str) -> int:
    """A clock offset within +-MAX_OFFSET_NS (so timestamp sums cannot wrap)."""
    if abs(offset) > MAX_OFFSET_NS:
        raise KinlogError(
            f"{where}: clock_offset_ns {offset} is out of range (|offset| <= 2^60 ns)"
        )
    return offset


@dataclass(frozen=True)
class SourceSpec:
    """One source of a session, as the manifest lists it."""

    name: str
    role: Role
    file: str
    skeleton: str
    to_global: np.ndarray = field(default_factory=lambda: np.eye(4))
    clock_offset_ns: int = 0
    joint_map: JointMap = field(default_factory=dict)
    """Mocap only: how fused joints come from its points (see ``kinlog.session.markers``)."""
    calibration: dict[str, Any] = field(default_factory=dict)
    """How ``to_global`` was estimated, when ``kinlog calibrate`` did it (residuals...)."""
    transform_source: str | None = None
    """Where ``to_global`` came from (``TRANSFORM_SOURCES``); None: inferred as version 1
    manifests are (see the module docstring)."""

    @property
    def origin(self) -> str:
        """``transform_source``, inferred when not set."""
        if self.transform_source is not None:
            return self.transform_source
        if self.calibration:
            return "calibration"
        return "identity" if np.allclose(self.to_global, np.eye(4)) else "given"

    @property
    def external(self) -> bool:
        """Whether the source file lies outside the session folder (an absolute path)."""
        return Path(self.file).is_absolute()

    def to_toml(self) -> dict[str, Any]:
        """The TOML table of this source."""
        doc: dict[str, Any] = {
            "name": self.name, "role": self.role, "file": self.file, "skeleton": self.skeleton,
            "clock_offset_ns": self.clock_offset_ns,
            "to_global": [[float(v) for v in row] for row in self.to_global],
            "transform_source": self.origin,
        }  # fmt: skip
        if self.joint_map:
            doc["joint_map"] = self.joint_map
        if self.calibration:
            doc["calibration"] = self.calibration
        return doc


@dataclass(frozen=True)
class Manifest:
    """A whole ``session.toml``."""

    name: str
    reference: str
    sources: tuple[SourceSpec, ...]
    kinlog_version: str = ""
    floor: dict[str, Any] = field(default_factory=dict)
    """The floor plane, when estimated (``up``, ``origin``, ``height``, ``source``)."""
    max_gap_s: float | None = None
    """Sync's gap bound for this session (None: ``kinlog.session.sync.MAX_GAP_S``)."""
    version: int = MANIFEST_VERSION
    """The version the manifest was read as (1: written before versions; saved as 2)."""

    @property
    def kinects(self) -> tuple[SourceSpec, ...]:
        """The Kinect sources in manifest order: the sensor axis of every frame group."""
        return tuple(s for s in self.sources if s.role == "kinect")

    @property
    def mocap(self) -> tuple[SourceSpec, ...]:
        """The mocap sources (never on the fusion grid)."""
        return tuple(s for s in self.sources if s.role == "mocap")

    def source(self, name: str) -> SourceSpec:
        """The source called ``name``."""
        for spec in self.sources:
            if spec.name == name:
                return spec
        raise KinlogError(f"session {self.name!r} has no source {name!r}")

    def with_source(self, spec: SourceSpec) -> Manifest:
        """This manifest with ``spec`` replacing the source of the same name."""
        return replace(self, sources=tuple(spec if s.name == spec.name else s
                                           for s in self.sources))  # fmt: skip

    def save(self, directory: Path) -> None:
        """Write ``session.toml`` atomically."""
        doc = {
            "name": self.name,
            "reference": self.reference,
            "kinlog_version": self.kinlog_version or kinlog_version(),
            "manifest_version": MANIFEST_VERSION,
        }
        if self.max_gap_s is not None:
            doc["max_gap_s"] = float(self.max_gap_s)
        if self.floor:
            doc["floor"] = self.floor
        doc["sources"] = [s.to_toml() for s in self.sources]
        with atomic_path(directory / MANIFEST_NAME) as tmp:
            tmp.write_text(tomli_w.dumps(doc))


def migrate_manifest(doc: dict[str, Any], where: str) -> int:
    """The version ``doc`` was written in, checked: 1 (kinlog 0.1.0, no key) or 2. A version-1
    document is read with the rules of `parse_manifest` that infer what it lacks
    (``transform_source``); a newer one is refused (see ``CHANGELOG.md`` for each step)."""
    version = doc.get("manifest_version", 1)
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise KinlogError(f"{where}: field 'manifest_version' must be a positive integer")
    if version > MANIFEST_VERSION:
        raise KinlogError(
            f"{where}: manifest version {version} is newer than this kinlog reads "
            f"({MANIFEST_VERSION}); upgrade kinlog"
        )
    return version


def load_manifest(directory: Path) -> Manifest:
    """Read and validate ``DIR/session.toml``; errors name the file and the field."""
    path = directory / MANIFEST_NAME
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise KinlogError(f"{directory}: not a kinlog session (no {MANIFEST_NAME})") from None
    except (OSError, UnicodeDecodeError) as err:
        raise KinlogError(f"{path}: cannot read: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise KinlogError(f"{path}: not valid TOML: {err}") from err
    return parse_manifest(doc, path)


def _field(doc: dict[str, Any], key: str, kind: type, where: str) -> Any:
    if key not in doc:
        raise KinlogError(f"{where}: missing field {key!r}")
    value = doc[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise KinlogError(f"{where}: field {key!r} must be {kind.__name__}, not {value!r}")
    return value


def parse_manifest(doc: dict[str, Any], path: Path) -> Manifest:
    """A validated manifest from its TOML document."""
    where = str(path)
    version = migrate_manifest(doc, where)
    check_keys(doc, TOP_KEYS, where)
    sources = []
    for i, raw in enumerate(_field(doc, "sources", list, where)):
        at = f"{where}: sources[{i}]"
        if not isinstance(raw, dict):
            raise KinlogError(f"{at}: must be a table")
        check_keys(raw, SOURCE_KEYS, at)
        origin = raw.get("transform_source")
        if origin is not None and origin not in TRANSFORM_SOURCES:
            raise KinlogError(f"{at}: transform_source must be one of {TRANSFORM_SOURCES}, "
                              f"not {origin!r}")  # fmt: skip
        role = _field(raw, "role", str, at)
        if role not in ROLES:
            raise KinlogError(f"{at}: field 'role' must be one of {ROLES}, not {role!r}")
        joint_map = raw.get("joint_map", {})
        MarkerMapping.parse(joint_map, f"{at}: field 'joint_map'")  # validates
        sources.append(SourceSpec(
            name=check_name(_field(raw, "name", str, at), at), role=role,
            file=check_file(_field(raw, "file", str, at), at),
            skeleton=_field(raw, "skeleton", str, at),
            to_global=rigid_transform(raw.get("to_global", np.eye(4).tolist()), f"{at}: to_global"),
            clock_offset_ns=check_offset(_field(raw, "clock_offset_ns", int, at), at)
            if "clock_offset_ns" in raw else 0,
            joint_map=joint_map,
            calibration=dict(raw.get("calibration", {})),
            transform_source=origin,
        ))  # fmt: skip
    floor = doc.get("floor", {})
    if not isinstance(floor, dict):
        raise KinlogError(f"{where}: [floor] must be a table")
    check_keys(floor, FLOOR_KEYS, f"{where}: [floor]")
    max_gap = doc.get("max_gap_s")
    if max_gap is not None and (not isinstance(max_gap, int | float) or isinstance(max_gap, bool)
                                or not 0 < max_gap < 1e6):  # fmt: skip
        raise KinlogError(f"{where}: max_gap_s must be a positive number of seconds, "
                          f"not {max_gap!r}")  # fmt: skip
    manifest = Manifest(
        name=_field(doc, "name", str, where),
        reference=_field(doc, "reference", str, where),
        sources=tuple(sources),
        kinlog_version=str(doc.get("kinlog_version", "")),
        floor=dict(floor),
        max_gap_s=None if max_gap is None else float(max_gap),
        version=version,
    )
    _check_sources(manifest, where)
    return manifest


def _check_sources(manifest: Manifest, where: str) -> None:
    names = [s.name for s in manifest.sources]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise KinlogError(f"{where}: source name {duplicated[0]!r} appears twice")
    if not manifest.kinects:
        raise KinlogError(f"{where}: a session needs at least one kinect source")
    if manifest.reference not in [s.name for s in manifest.kinects]:
        raise KinlogError(
            f"{where}: field 'reference' is {manifest.reference!r}, which is not a kinect "
            f"source (kinects: {', '.join(s.name for s in manifest.kinects)})"
        )


def rigid_transform(value: Any, where: str) -> np.ndarray:
    """A 4x4 rigid transform from a nested list, or a table with ``matrix`` (4x4) or with
    ``rotation`` (3x3) and ``translation`` (3, metres); refuses anything not rigid."""
    if isinstance(value, dict):
        if "matrix" in value:
            return rigid_transform(value["matrix"], where)
        if "rotation" in value and "translation" in value:
            matrix = np.eye(4)
            try:
                matrix[:3, :3] = np.asarray(value["rotation"], dtype=float)
                matrix[:3, 3] = np.asarray(value["translation"], dtype=float)
            except (ValueError, TypeError) as err:
                message = "rotation must be 3x3 and translation 3 numbers"
                raise KinlogError(f"{where}: {message}") from err
            return rigid_transform(matrix.tolist(), where)
        raise KinlogError(f"{where}: give 'matrix' (4x4) or 'rotation' and 'translation'")
    try:
        matrix = np.asarray(value, dtype=float)
    except (ValueError, TypeError) as err:
        raise KinlogError(f"{where}: not a 4x4 matrix of numbers") from err
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise KinlogError(f"{where}: must be a finite 4x4 matrix, got shape {matrix.shape}")
    rot = matrix[:3, :3]
    if (np.abs(rot.T @ rot - np.eye(3)).max() > RIGID_TOLERANCE
            or abs(np.linalg.det(rot) - 1) > RIGID_TOLERANCE
            or not np.allclose(matrix[3], [0, 0, 0, 1])):  # fmt: skip
        raise KinlogError(f"{where}: not a rigid transform (rotation must be orthonormal with "
                          "determinant +1, last row 0 0 0 1)")  # fmt: skip
    return matrix
