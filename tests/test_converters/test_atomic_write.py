"""The atomic writer's temp files: removed when a write fails (any BaseException, SIGTERM
included), and the leftovers of a SIGKILLed writer removed by the next write to the same
target, with the previous output intact throughout. Real subprocesses, bounded in time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

from converters.arrow_file import REPORT_KEY, atomic_path, stale_temp_files, write_arrow
from converters.base import ConversionReport

ROOT = Path(__file__).resolve().parents[2]

# A child that writes an Arrow file slowly (a batch every 20 ms for up to 20 s), so the
# parent can signal it mid-write.
CHILD = """
import sys, time
import pyarrow as pa
import pyarrow.ipc as ipc
from converters.arrow_file import write_arrow
from converters.base import ConversionReport
schema = pa.schema([pa.field("x", pa.int64())])
def batches():
    for i in range(1000):
        time.sleep(0.02)
        yield pa.RecordBatch.from_arrays([pa.array(range(200_000))], schema=schema)
write_arrow(sys.argv[1], schema, batches(), ConversionReport())
"""

SCHEMA = pa.schema([pa.field("x", pa.int64())])


def temps(target: Path) -> list[Path]:
    return sorted(target.parent.glob(f".{target.name}.*.tmp"))


def write_small(target: Path, values: list[int]) -> ConversionReport:
    batch = pa.RecordBatch.from_pydict({"x": values}, schema=SCHEMA)
    return write_arrow(target, SCHEMA, [batch], ConversionReport())


def read_x(target: Path) -> list[int]:
    with ipc.open_file(target) as f:
        return f.read_all().column("x").to_pylist()


def start_child(target: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(target)], env=env,
                             stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 20
    while not (temps(target) and temps(target)[0].stat().st_size > 0):
        if time.monotonic() > deadline or child.poll() is not None:
            child.kill()
            pytest.fail(f"the child never started writing: {child.stderr.read()!r}")  # type: ignore[union-attr]
        time.sleep(0.02)
    return child


def test_temp_file_names_its_writer_and_goes_on_keyboard_interrupt(tmp_path: Path) -> None:
    target = tmp_path / "out.arrow"
    write_small(target, [1, 2])
    with pytest.raises(KeyboardInterrupt), atomic_path(target) as tmp:
        assert tmp.name.startswith(f".out.arrow.{os.getpid()}.") and tmp.suffix == ".tmp"
        tmp.write_bytes(b"partial")
        raise KeyboardInterrupt
    assert temps(target) == [] and read_x(target) == [1, 2]


def test_sigterm_mid_write_removes_the_temp_file(tmp_path: Path) -> None:
    target = tmp_path / "out.arrow"
    write_small(target, [7])
    child = start_child(target)
    child.send_signal(signal.SIGTERM)
    assert child.wait(timeout=20) == 128 + signal.SIGTERM
    assert temps(target) == []
    assert read_x(target) == [7]  # the previous output is untouched


def test_sigkill_leftover_is_removed_by_the_next_write(tmp_path: Path) -> None:
    target = tmp_path / "out.arrow"
    write_small(target, [7])
    child = start_child(target)
    child.kill()
    child.wait(timeout=20)
    left = temps(target)
    assert len(left) == 1 and f".{child.pid}." in left[0].name and left[0].stat().st_size > 0
    assert read_x(target) == [7]
    assert stale_temp_files(target) == left  # its writer is dead
    report = write_small(target, [8, 9])
    assert temps(target) == [] and read_x(target) == [8, 9]
    assert any("interrupted earlier write" in n for n in report.notes)
    with ipc.open_file(target) as f:  # the note is stored with the file
        _, custom = f.get_batch_with_custom_metadata(f.num_record_batches - 1)
        assert b"interrupted earlier write" in custom[REPORT_KEY]


def test_a_live_writers_temp_file_is_left_alone(tmp_path: Path) -> None:
    target = tmp_path / "out.arrow"
    child = start_child(target)
    try:
        assert stale_temp_files(target) == []
        write_small(target, [1])  # a concurrent write of the same target
        assert len(temps(target)) == 1  # the child's, still being written
    finally:
        child.kill()
        child.wait(timeout=20)
