"""Which reader reads a file: chosen by suffix, confirmed by content, overridable by name.

A suffix narrows the candidates (``.csv`` is several formats), the content sniffers decide.
Files of known formats kinlog does not read (raw sensor recordings) get a refusal that says
what to export instead, rather than a parse error on binary data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from converters import (
    arrow_file,
    azure_csv,
    azure_json,
    bvh,
    c3d,
    kinect_csv,
    kinlog_mcap,
    motive_csv,
    ntu,
    rosbag,
)
from converters.base import SkeletonReader
from converters.errors import ConversionError

_HEAD_BYTES = 64 * 1024
COMMON_OPTIONS = frozenset({"allow_truncated", "max_extent_m"})
"""Options of every reader (:class:`converters.base.ReaderOptions`)."""


@dataclass(frozen=True)
class Format:
    """A readable format: its name (``--format``), suffixes, sniffer and reader; ``directory``
    recognises the formats stored as a directory (a ROS 2 bag)."""

    name: str
    description: str
    suffixes: tuple[str, ...]
    sniff: Callable[[bytes], bool]
    open: Callable[..., SkeletonReader]
    options: frozenset[str] = frozenset()
    directory: Callable[[Path], bool] | None = None


def _text_sniffer(sniff: Callable[[str], bool]) -> Callable[[bytes], bool]:
    """Adapt a sniffer of decoded text to the file's first bytes (binary data: False)."""

    def sniff_bytes(head: bytes) -> bool:
        try:
            text = head.decode("utf-8", errors="strict")
        except UnicodeDecodeError as err:  # the head may end inside a multi-byte character
            text = head[: err.start].decode("utf-8")
            if err.start < len(head) - 4:
                return False
        return sniff(text.replace("\r\n", "\n"))

    return sniff_bytes


FORMATS: dict[str, Format] = {
    f.name: f
    for f in (
        Format(ntu.FORMAT, "NTU RGB+D .skeleton (Kinect v2 SDK dump)", (".skeleton",),
               _text_sniffer(ntu.sniff), ntu.NtuReader),
        Format(kinect_csv.FORMAT, "Kinect v2 joint CSV (KinectReader)", (".csv", ".txt"),
               _text_sniffer(kinect_csv.sniff), kinect_csv.KinectCsvReader),
        Format(azure_csv.FORMAT, "Azure Kinect body-tracking CSV", (".csv",),
               _text_sniffer(azure_csv.sniff), azure_csv.AzureCsvReader,
               frozenset({"orientations"})),
        Format(motive_csv.FORMAT, "OptiTrack Motive CSV export", (".csv",),
               _text_sniffer(motive_csv.sniff), motive_csv.MotiveCsvReader),
        Format(azure_json.FORMAT, "Azure Kinect offline_processor JSON", (".json",),
               _text_sniffer(azure_json.sniff), azure_json.AzureJsonReader),
        Format(c3d.FORMAT, "C3D motion capture (via ezc3d)", (".c3d",), c3d.sniff_bytes,
               c3d.C3dReader),
        Format(bvh.FORMAT, "BVH motion capture (hierarchy and motion)", (".bvh",),
               _text_sniffer(bvh.sniff), bvh.BvhReader, frozenset({"units"})),
        Format(rosbag.FORMAT_ROS1, "ROS 1 bag: tf, MarkerArray or PoseArray skeletons", (".bag",),
               rosbag.sniff_ros1, rosbag.RosbagReader, rosbag.OPTIONS),
        Format(rosbag.FORMAT_ROS2, "ROS 2 bag (directory, .db3 or .mcap): tf, MarkerArray or "
               "PoseArray skeletons", (".db3", ".mcap"), rosbag.sniff_ros2, rosbag.RosbagReader,
               rosbag.OPTIONS, rosbag.is_ros2_directory),
        Format(kinlog_mcap.FORMAT, "kinlog MCAP export (kinlog export --mcap)", (".mcap",),
               kinlog_mcap.sniff_bytes, kinlog_mcap.KinlogMcapReader, frozenset({"topic"})),
        Format(arrow_file.FORMAT, "kinlog Arrow IPC file", (".arrow", ".arrows", ".feather"),
               arrow_file.sniff_bytes, arrow_file.ArrowReader),
    )
}  # fmt: skip

# Known formats that hold raw sensor streams, not skeletons: say what to do instead.
REFUSED: dict[str, str] = {
    ".mkv": "an Azure Kinect recording (raw colour/depth/IR streams, no skeletons); run the "
    "Body Tracking SDK's offline_processor on it and convert the JSON or CSV it writes",
    ".xef": "a Kinect Studio recording (raw Kinect v2 streams); play it back through Kinect "
    "Studio into a body-frame logger (e.g. KinectReader) and convert that CSV",
}


def detect(path: str | Path) -> Format:
    """The format of ``path``: suffix candidates first, then every sniffer; a directory is
    one of the directory formats or nothing."""
    path = Path(path)
    if path.is_dir():
        for fmt in FORMATS.values():
            if fmt.directory is not None and fmt.directory(path):
                return fmt
        raise ConversionError(path, "a directory, and no ROS 2 bag (no rosbag2 metadata.yaml)")
    suffix = path.suffix.lower()
    if suffix in REFUSED:
        raise ConversionError(path, f"this is {REFUSED[suffix]}")
    try:
        with open(path, "rb") as fh:
            head = fh.read(_HEAD_BYTES)
    except OSError as err:
        raise ConversionError(path, f"cannot read: {err.strerror}") from err
    if not head:
        raise ConversionError(path, "empty file")
    by_suffix = [f for f in FORMATS.values() if suffix in f.suffixes]
    others = [f for f in FORMATS.values() if suffix not in f.suffixes]
    for fmt in by_suffix + others:
        if fmt.sniff(head):
            return fmt
    expected = ", ".join(f.name for f in by_suffix) or "any known format"
    raise ConversionError(
        path, f"content is not {expected}; pass --format (one of {', '.join(FORMATS)})"
    )


def open_reader(
    path: str | Path,
    format: str | None = None,
    source: str | None = None,
    **options: object,
) -> SkeletonReader:
    """A reader for ``path`` (not yet entered: use it in ``with``).

    ``format`` overrides detection; ``options`` are format-specific (``orientations`` for
    the Azure CSV) and refused by formats that do not take them, except the ones every
    reader takes (:data:`COMMON_OPTIONS`): ``allow_truncated`` (convert the complete
    frames of a truncated file, noting it in the report, instead of refusing it) and
    ``max_extent_m`` (the position bound, default
    :data:`converters.bounds.POSITION_EXTENT_M`).
    """
    if format is None:
        fmt = detect(path)
    elif format in FORMATS:
        fmt = FORMATS[format]
    else:
        raise ConversionError(path, f"unknown format {format!r}; known: {', '.join(FORMATS)}")
    given = {k for k, v in options.items() if v is not None}
    if given - fmt.options - COMMON_OPTIONS:
        raise ConversionError(path, f"format {fmt.name} takes no option {sorted(given)[0]!r}")
    return fmt.open(path, source=source, **{k: options[k] for k in given})
