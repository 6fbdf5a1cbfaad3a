"""A seeded mutation campaign over every format, binary ones included (see ``fuzzing.py``):
truncations, byte flips, insertions and absurd numbers over the real files in
``../shared/data`` and generated bags, MCAP and ``.arrow`` files. Every mutant converts to
valid data or raises ConversionError; never another exception, an absurd value or a silent
truncation. ``benchmarks/fuzz_convert.py`` runs the longer campaign."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import SHARED_DATA
from fuzzing import Seed, build_seeds, campaign

MUTANTS_PER_SEED = 24  # about 15 s in all (unloaded); the benchmark runs hundreds


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> list[Seed]:
    shared = SHARED_DATA if SHARED_DATA.is_dir() else None
    return build_seeds(tmp_path_factory.mktemp("seeds"), shared)


def test_every_seed_converts_unmutated(seeds: list[Seed]) -> None:
    """Refusing everything is not robustness: each seed converts (build_seeds checks it)."""
    formats = {s.format for s in seeds}
    assert {"ros1_bag", "ros2_bag", "kinlog_mcap", "kinlog_arrow", "azure_kinect_json"} <= formats
    if SHARED_DATA.is_dir():
        assert {"ntu_skeleton", "kinect_v2_csv", "azure_kinect_csv", "motive_csv", "bvh",
                "c3d"} <= formats  # fmt: skip


def test_mutants_convert_validly_or_fail_cleanly(seeds: list[Seed], tmp_path: Path) -> None:
    counts = campaign(seeds, MUTANTS_PER_SEED, tmp_path, rng_seed=21)
    for fmt, outcome in counts.items():
        assert sum(outcome.values()) > 0, fmt
    # Mutations are mostly fatal for a text format, but some (a number beyond the extent,
    # a flipped digit) must still convert: a reader refusing every mutant is too strict.
    assert sum(c["converted"] for c in counts.values()) > 0
