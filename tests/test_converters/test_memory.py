"""Converters stream: peak memory does not grow with the size of the input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from kinlog.simulate.samples import write_large_ntu

CONVERT = """
from converters.registry import open_reader
from converters.arrow_file import write_arrow
with open_reader({src!r}) as r:
    write_arrow({out!r}, r.schema, r.batches(), r.report)
print(next(l for l in open('/proc/self/status') if l.startswith('VmHWM')).split()[1])
"""


def peak_mb(src: Path, out: Path) -> float:
    """Peak RSS of a fresh interpreter converting ``src`` (its own VmHWM, not ru_maxrss,
    which Linux carries over from the parent across fork and exec)."""
    code = CONVERT.format(src=str(src), out=str(out))
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)  # fmt: skip
    return int(result.stdout.split()[-1]) / 1024


def test_peak_memory_is_bounded(tmp_path: Path) -> None:
    small, large = tmp_path / "small.skeleton", tmp_path / "large.skeleton"
    write_large_ntu(small, 25_000_000)  # a few batches: past warm-up
    write_large_ntu(large, 100_000_000)
    small_peak = peak_mb(small, tmp_path / "small.arrow")
    large_peak = peak_mb(large, tmp_path / "large.arrow")
    # Four times the input, the same working set: one batch of text, numbers and Arrow.
    assert large_peak - small_peak < 30, (small_peak, large_peak)
    assert large_peak < 300
