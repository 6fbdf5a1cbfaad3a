"""Mutated inputs never crash a converter: they convert, or raise the one error class naming
the file and where in it. Hypothesis drives truncation, garbling, swapped columns and wrong
encodings over a small valid file of every text format; capped to keep the suite fast."""

from __future__ import annotations

from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from converters.errors import ConversionError
from converters.registry import open_reader
from kinlog.simulate.samples import (
    wave_motion,
    write_azure_csv,
    write_azure_json,
    write_kinect_csv,
    write_motive_csv,
    write_ntu,
)

EXAMPLES = 40


def _samples(folder: Path) -> dict[str, bytes]:
    motion = wave_motion(4, n_bodies=2)
    writers = {
        "a.skeleton": lambda p: write_ntu(p, motion),
        "k.csv": lambda p: write_kinect_csv(p, motion),
        "az.csv": lambda p: write_azure_csv(p, motion),
        "m.csv": lambda p: write_motive_csv(
            p, {"a": motion.positions[:, 0, 0], "b": motion.positions[:, 0, 1]}
        ),
        "body.json": lambda p: write_azure_json(p, motion),
    }
    out = {}
    for name, write in writers.items():
        write(folder / name)
        out[name] = (folder / name).read_bytes()
    return out


SAMPLES = _samples(Path(__import__("tempfile").mkdtemp(prefix="kinlog-fuzz-")))


@st.composite
def mutated(draw: st.DrawFn) -> tuple[str, bytes]:
    name = draw(st.sampled_from(sorted(SAMPLES)))
    data = SAMPLES[name]
    kind = draw(st.sampled_from(["truncate", "garble", "swap", "encoding", "lines"]))
    if kind == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif kind == "garble":
        for _ in range(draw(st.integers(1, 8))):
            at = draw(st.integers(0, len(data) - 1))
            data = data[:at] + bytes([draw(st.integers(0, 255))]) + data[at + 1 :]
    elif kind == "swap":
        lines = data.split(b"\n")
        i = draw(st.integers(0, len(lines) - 1))
        sep = b";" if name == "az.csv" else b"," if name.endswith(".csv") else b" "
        cells = lines[i].split(sep)
        if len(cells) > 1:
            a, b = draw(st.integers(0, len(cells) - 1)), draw(st.integers(0, len(cells) - 1))
            cells[a], cells[b] = cells[b], cells[a]
        lines[i] = sep.join(cells)
        data = b"\n".join(lines)
    elif kind == "encoding":
        text = data.decode()
        codec = draw(st.sampled_from(["utf-16", "utf-32", "latin-1"]))
        data = (text.replace("0", "\u00e9", 1) if codec == "latin-1" else text).encode(codec)
    else:
        lines = data.split(b"\n")
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["drop", "dup", "blank"]))
        lines = (
            lines[:i] + lines[i + 1 :]
            if op == "drop"
            else [*lines[:i], lines[i], *lines[i:]]
            if op == "dup"
            else [*lines[:i], b"", *lines[i:]]
        )
        data = b"\n".join(lines)
    return name, data


@settings(
    max_examples=EXAMPLES * len(SAMPLES),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(case=mutated())
def test_mutations_convert_or_fail_cleanly(tmp_path: Path, case: tuple[str, bytes]) -> None:
    name, data = case
    path = tmp_path / name
    path.write_bytes(data)
    try:
        with open_reader(path) as reader:
            for _ in reader.batches():
                pass
    except ConversionError as err:
        message = str(err)
        assert message.startswith(str(path)), message
        assert "\n" not in message
        assert any(
            w in message
            for w in ("line ", "record", "header", "tail", "byte", "content is", "empty file")
        ), message
