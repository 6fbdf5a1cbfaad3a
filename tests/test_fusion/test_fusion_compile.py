"""The kernel compiles once per machine: a second process with the same numba cache directory
loads every kernel function from the cache instead of compiling it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CHILD = """
import json
import numpy as np
from numba.core.registry import CPUDispatcher
from fusion import FrameBlock, FrameGroup, FusionConfig, kernel, make_method

group = FrameGroup(0, np.zeros((2, 3, 3)), np.full((2, 3), 2, np.uint8), np.ones((2, 3), bool))
method = make_method("default", FusionConfig(), 2, 3)
method.step(group)
method.run_block(FrameBlock.from_groups([group, group]))
stats = {
    name: [sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values())]
    for name, f in vars(kernel).items()
    if isinstance(f, CPUDispatcher)
}
print(json.dumps(stats))
"""


def run_child(cache_dir: Path) -> dict[str, list[int]]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def snapshot(cache_dir: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in cache_dir.rglob("*") if p.is_file()}


def test_a_second_process_loads_the_kernel_from_the_cache(tmp_path):
    first = run_child(tmp_path)
    files = snapshot(tmp_path)
    second = run_child(tmp_path)
    # the first process compiled (a fresh cache has nothing to hit) and wrote index files
    assert first["run_fusion"] == [0, 1] and first["fusion_block"] == [0, 1]
    assert all(hits == 0 for hits, _ in first.values())
    assert sum(misses for _, misses in first.values()) > 5  # the block and its equations
    assert any(name.endswith(".nbi") for name in files)
    assert any("run_fusion" in name for name in files)
    # the second loaded the entry (and with it everything it calls), compiled nothing, and
    # wrote nothing new
    assert second["run_fusion"] == [1, 0]
    assert all(misses == 0 for _, misses in second.values())
    assert snapshot(tmp_path) == files
