"""The mutation campaign shared by ``test_fuzz_formats.py`` and ``benchmarks/fuzz_convert.py``.

Seeds are the real files of ``../shared/data`` plus generated bags (ROS 1 lz4, ROS 2 sqlite3
and MCAP storage), a kinlog MCAP, a kinlog ``.arrow`` and an Azure JSON. Each mutant (a
truncation, byte flips, an insertion, or a number replaced by an absurd one) is converted
and must either convert to valid data or raise :class:`ConversionError`:

- valid data: tracking states in {0, 1, 2}; a tracked joint's position finite and within
  the extent; an untracked one NaN or within the extent; timestamps and frames within
  +-2**62;
- a truncated file (a prefix of the seed) that converts gives exactly a prefix of the
  seed's rows, and for formats that say how much they hold, all of them: a silent
  truncation or a partial row would differ;
- an error is one line that starts with the file's path.
"""

from __future__ import annotations

import random
import re
import shutil
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from converters.arrow_file import write_arrow
from converters.base import ConversionReport
from converters.bounds import POSITION_EXTENT_M, TIMESTAMP_LIMIT_NS
from converters.errors import ConversionError
from converters.kinlog_mcap import KinlogMcapWriter
from converters.registry import open_reader
from converters.schema import positions_array, tracking_array

ABSURD = ["1e30", "-1e30", "nan", "inf", "-inf", "1e17", "-9e18", "99999999999999999999", "7"]


@dataclass
class Seed:
    """One unmutated input: its bytes, where mutants of it go, the reader options it needs,
    and whether its format states how much it holds (truncation must then be caught)."""

    name: str
    format: str
    data: bytes
    suffix: str
    options: dict[str, object] = field(default_factory=dict)
    counted: bool = False
    text: bool = False
    reference: pa.Table | None = None


def convert_with_report(path: Path, options: dict[str, object]
                        ) -> tuple[pa.Table, ConversionReport]:  # fmt: skip
    """The whole conversion of ``path``: every batch the reader yields as one table, and
    the reader's report."""
    with open_reader(path, **options) as reader:  # type: ignore[arg-type]
        batches = list(reader.batches())
        return pa.Table.from_batches(batches, schema=reader.schema), reader.report


def convert(path: Path, options: dict[str, object]) -> pa.Table:
    """The whole conversion of ``path`` as one table."""
    return convert_with_report(path, options)[0]


def check_valid(table: pa.Table) -> None:
    """The invariants every converted table holds, whatever its input."""
    if table.num_rows == 0:
        return
    states = tracking_array(table)
    positions = positions_array(table)
    assert np.isin(states, (0, 1, 2)).all(), "tracking state outside {0, 1, 2}"
    tracked = states > 0
    within = (np.abs(positions) <= POSITION_EXTENT_M).all(axis=2)
    assert within[tracked].all(), "a tracked joint is not finite or beyond the extent"
    untracked_ok = within | np.isnan(positions).all(axis=2)
    assert untracked_ok[~tracked].all(), "an untracked joint holds an absurd value"
    for name in ("timestamp_ns", "device_timestamp_ns", "frame"):
        col = table.column(name).to_numpy().astype(np.float64)
        assert (np.abs(col) <= TIMESTAMP_LIMIT_NS).all(), f"{name} beyond +-2**62"


def same_rows(got: pa.Table, want: pa.Table) -> bool:
    """True when ``got`` holds exactly the first rows of ``want`` (NaN equal to NaN)."""
    if got.num_rows > want.num_rows:
        return False
    head = want.slice(0, got.num_rows)
    for name in ("frame", "timestamp_ns", "body_id"):
        if got.column(name).to_pylist() != head.column(name).to_pylist():
            return False
    return np.array_equal(
        positions_array(got), positions_array(head), equal_nan=True
    ) and np.array_equal(tracking_array(got), tracking_array(head))


def mutate(seed: Seed, rng: random.Random) -> tuple[str, bytes]:
    """A mutant of ``seed``: (kind, bytes)."""
    data = seed.data
    kinds = ["truncate", "flip", "insert"] + (["number"] if seed.text else [])
    kind = rng.choice(kinds)
    if kind == "truncate":
        return kind, data[: rng.randrange(len(data))]
    if kind == "flip":
        out = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            out[rng.randrange(len(out))] = rng.randrange(256)
        return kind, bytes(out)
    if kind == "insert":
        at = rng.randrange(len(data))
        junk = rng.choice([b"[" * rng.randint(1, 64), bytes(rng.randrange(256) for _ in range(16))])
        return kind, data[:at] + junk + data[at:]
    numbers = list(re.finditer(rb"-?\d+(?:\.\d+)?(?:e-?\d+)?", data[: 1 << 20]))
    if not numbers:
        return "flip", data
    found = rng.choice(numbers)
    absurd = rng.choice(ABSURD).encode()
    return kind, data[: found.start()] + absurd + data[found.end() :]


def run_mutant(seed: Seed, kind: str, data: bytes, folder: Path) -> str:
    """Convert one mutant; 'converted' or 'refused', or an AssertionError saying what broke."""
    path = folder / f"mutant{seed.suffix}"
    path.write_bytes(data)
    if kind == "truncate":
        check_allow_truncated(seed, data, path)
    try:
        table = convert(path, seed.options)
    except ConversionError as err:
        message = str(err)
        assert message.startswith(str(path)), message
        assert "\n" not in message, message
        return "refused"
    check_valid(table)
    if kind == "truncate" and seed.reference is not None and seed.data.startswith(data):
        assert same_rows(table, seed.reference), (
            f"{seed.name}: a truncation to {len(data)} bytes converted to rows that are not "
            "a prefix of the file's"
        )
        if seed.counted:
            assert table.num_rows == seed.reference.num_rows, (
                f"{seed.name}: silent truncation: {table.num_rows} of "
                f"{seed.reference.num_rows} rows from {len(data)} of {len(seed.data)} bytes"
            )
    return "converted"


def check_allow_truncated(seed: Seed, data: bytes, path: Path) -> None:
    """With ``allow_truncated`` a truncation converts its complete frames only, and a
    counted format says in the report that frames are missing."""
    try:
        table, report = convert_with_report(path, {**seed.options, "allow_truncated": True})
    except ConversionError:
        return
    check_valid(table)
    assert seed.reference is not None
    assert same_rows(table, seed.reference), (
        f"{seed.name}: allow_truncated on {len(data)} bytes converted rows that are not a "
        "prefix of the file's (a partial row?)"
    )
    if seed.counted and table.num_rows < seed.reference.num_rows:
        assert report.truncated > 0 and any("truncated" in n for n in report.notes), (
            f"{seed.name}: {table.num_rows} of {seed.reference.num_rows} rows and the report "
            "does not say the file was truncated"
        )


def campaign(
    seeds: list[Seed],
    per_seed: int,
    folder: Path,
    rng_seed: int = 21,
    on_case: Callable[[Seed, str, str], None] | None = None,
) -> dict[str, Counter[str]]:
    """``per_seed`` mutants of every seed; per format, how many converted or were refused."""
    rng = random.Random(rng_seed)
    counts: dict[str, Counter[str]] = {}
    for seed in seeds:
        for _ in range(per_seed):
            kind, data = mutate(seed, rng)
            outcome = run_mutant(seed, kind, data, folder)
            counts.setdefault(seed.format, Counter())[outcome] += 1
            if on_case is not None:
                on_case(seed, kind, outcome)
    return counts


def _real(shared: Path) -> list[Seed]:
    files = [
        ("ntu", "ntu_skeleton", "ntu/S001C001P001R001A001.skeleton", True),
        ("ntu_crlf", "ntu_skeleton", "ntu/S001C001P001R001A011.skeleton", True),
        ("kinect_csv", "kinect_v2_csv", "kinect-v2-csv/KinectReader_joints.csv", False),
        ("azure_csv", "azure_kinect_csv", "azure-dual/set01_master_positions_3d.csv", False),
        ("motive", "motive_csv", "optitrack/test_markers_enabled.csv", True),
        ("bvh", "bvh", "bvh/npybvh_cmu_example.bvh", True),
        ("c3d", "c3d", "c3d/Vicon.c3d", True),
        ("ros1_real", "ros1_bag", "ros1/example.bag", False),
    ]
    seeds = []
    for name, fmt, rel, counted in files:
        path = shared / rel
        if path.is_file():
            seeds.append(Seed(name, fmt, path.read_bytes(), path.suffix, counted=counted,
                              text=fmt not in ("c3d", "ros1_bag")))  # fmt: skip
    return seeds


def _generated(folder: Path) -> list[Seed]:
    from kinlog.simulate.samples import wave_motion, write_azure_json, write_ros_bag

    motion = wave_motion(40, n_bodies=2)
    seeds = []
    json_path = folder / "body.json"
    write_azure_json(json_path, motion)
    seeds.append(Seed("azure_json", "azure_kinect_json", json_path.read_bytes(), ".json",
                      text=True))  # fmt: skip
    bag = folder / "gen.bag"
    write_ros_bag(bag, motion, "openni_tf", compression="lz4")
    seeds.append(Seed("ros1_lz4", "ros1_bag", bag.read_bytes(), ".bag"))
    for storage, suffix in (("sqlite3", ".db3"), ("mcap", ".mcap")):
        bag_dir = folder / f"gen_ros2_{storage}"
        write_ros_bag(bag_dir, motion, "azure_markers", ros=2, storage=storage)
        store = next(p for p in bag_dir.iterdir() if p.suffix == suffix)
        seeds.append(Seed(f"ros2_{storage}", "ros2_bag", store.read_bytes(), suffix))
        shutil.rmtree(bag_dir)
    # kinlog's own files, from the generated bag's skeleton rows.
    with open_reader(bag) as reader:
        batches = list(reader.batches())
        schema, report = reader.schema, reader.report
    arrow = folder / "gen.arrow"
    write_arrow(arrow, schema, batches, report)
    seeds.append(Seed("arrow", "kinlog_arrow", arrow.read_bytes(), ".arrow", counted=True))
    mcap = folder / "gen.mcap"
    with KinlogMcapWriter(mcap) as writer:
        stream = writer.add_stream("gen", schema)
        for batch in batches:
            writer.write(stream, batch)
    seeds.append(Seed("kinlog_mcap", "kinlog_mcap", mcap.read_bytes(), ".mcap"))
    return seeds


def build_seeds(folder: Path, shared: Path | None) -> list[Seed]:
    """Every seed, each checked to convert unmutated (refusing everything is not robust);
    ``reference`` is set to its table."""
    seeds = (_real(shared) if shared is not None and shared.is_dir() else []) + _generated(folder)
    mapping = folder / "turtles.toml"
    mapping.write_text('[joints]\nturtle1 = "turtle1"\nturtle2 = "turtle2"\n')
    for seed in seeds:
        if seed.name == "ros1_real":
            seed.options = {"mapping": str(mapping)}
        path = folder / f"seed-{seed.name}{seed.suffix}"
        path.write_bytes(seed.data)
        seed.reference = convert(path, seed.options)
        assert seed.reference.num_rows > 0, f"seed {seed.name} converts to no rows"
        check_valid(seed.reference)
        path.unlink()
    return seeds
