"""The long mutation campaign of issue #21: per format, how many mutants converted to valid
data and how many were refused with a ConversionError (anything else fails the run).

    PYTHONPATH=. python benchmarks/fuzz_convert.py [--mutants 300] [--seed 21]

Seeds and checks are those of ``tests/test_converters/fuzzing.py`` (real files from
``../shared/data`` when present, plus generated bags, MCAP and ``.arrow`` files)."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "test_converters"))

from fuzzing import build_seeds, campaign  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mutants", type=int, default=300, help="mutants per seed file")
    parser.add_argument("--seed", type=int, default=21, help="random seed")
    args = parser.parse_args()
    shared = ROOT.parent / "shared" / "data"
    with tempfile.TemporaryDirectory(prefix="kinlog-fuzz-") as tmp:
        folder = Path(tmp)
        seeds = build_seeds(folder, shared if shared.is_dir() else None)
        kinds: Counter[tuple[str, str, str]] = Counter()
        start = time.perf_counter()
        counts = campaign(seeds, args.mutants, folder, args.seed,
                          on_case=lambda s, k, o: kinds.update([(s.format, k, o)]))  # fmt: skip
        elapsed = time.perf_counter() - start
    print(f"{len(seeds)} seed files, {args.mutants} mutants each, seed {args.seed}, "
          f"{elapsed:.1f} s")  # fmt: skip
    print(f"{'format':<20}{'mutants':>9}{'converted':>11}{'refused':>9}")
    for fmt in sorted(counts):
        c = counts[fmt]
        print(f"{fmt:<20}{sum(c.values()):>9}{c['converted']:>11}{c['refused']:>9}")
    total = sum((counts[f] for f in counts), Counter())
    print(f"{'all':<20}{sum(total.values()):>9}{total['converted']:>11}{total['refused']:>9}")


if __name__ == "__main__":
    main()
