"""The viewer importer, live serving, and the size report."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.chunk as rrc
from rrd_helpers import read_rrd

from converters.ntu import NtuReader
from converters.schema import positions_array
from kinlog.record.recorder import RecordOptions, record_session, size_report
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import wave_motion, write_kinect_csv

IMPORTER = shutil.which("rerun-importer-kinlog")


@pytest.mark.skipif(
    IMPORTER is None, reason="rerun-importer-kinlog not installed (pip install -e .)"
)
def test_importer_on_a_real_file_and_one_it_declines(shared_data: Path, tmp_path: Path) -> None:
    src = shared_data / "ntu" / "S001C001P001R001A001.skeleton"
    out = tmp_path / "imported.rrd"
    with open(out, "wb") as fh:
        done = subprocess.run(
            [IMPORTER, str(src), "--recording_id", "r1", "--application_id", "kinlog-test"],
            stdout=fh,
            check=False,
        )
    assert done.returncode == 0
    columns, _, _ = read_rrd(out)
    skeleton = columns["/world/S001C001P001R001A001/skeleton"]
    with NtuReader(src) as reader:
        expected = positions_array(next(reader.batches()))
    assert skeleton["frame"] == list(range(103))
    np.testing.assert_allclose(skeleton["Points3D:positions"][0], expected[0], rtol=1e-6)
    assert [s.recording_id for s in rrc.RrdReader(out).recordings()] == ["r1"]
    for declined in (shared_data / "azure-dual" / "config.json", tmp_path / "x.mcap"):
        declined.touch() if not declined.exists() else None
        code = subprocess.run(
            [IMPORTER, str(declined), "--recording_id", "r2"], capture_output=True, check=False
        ).returncode
        assert code == rr.EXTERNAL_IMPORTER_INCOMPATIBLE_EXIT_CODE


def fused_frames_received(saved: Path, expected: int, deadline: float) -> list[int]:
    """The fused skeleton's frames a saving client has written so far, polled until there
    are ``expected`` of them or the deadline passes."""
    frames: list[int] = []
    while len(frames) < expected and time.monotonic() < deadline:
        time.sleep(0.5)
        if saved.exists() and saved.stat().st_size:
            columns, _, _ = read_rrd(saved)
            frames = columns["/world/fused/skeleton"].get("frame", [])
    return frames


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("live")
    for i in range(2):
        write_kinect_csv(tmp / f"k{i}.csv", wave_motion(60, seed=1, noise_seed=i))
    create_session(tmp / "s", [(f"k{i}", tmp / f"k{i}.csv") for i in range(2)])
    return tmp / "s"


def test_serve_reaches_a_late_client(session_dir: Path, tmp_path: Path) -> None:
    """record --serve on loopback; a headless client (rerun --save) joins after the recording
    is done and still receives every frame, because the server buffers."""
    port = _free_port()
    env = {**os.environ, "RERUN_ANALYTICS": "false"}
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "kinlog.cli",
            "record",
            str(session_dir),
            "--serve",
            "--port",
            str(port),
        ],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = ""
        deadline = time.monotonic() + 60
        while "serving on" not in line and time.monotonic() < deadline:
            line = server.stderr.readline() if server.stderr else ""
        assert "serving on" in line, line
        saved = tmp_path / "client.rrd"
        client = subprocess.Popen(
            [
                "rerun",
                "--save",
                str(saved),
                "--port",
                str(_free_port()),
                f"rerun+http://127.0.0.1:{port}/proxy",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        try:
            assert fused_frames_received(saved, 60, deadline) == list(range(60))
        finally:
            client.send_signal(signal.SIGINT)
            client.wait(timeout=20)
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=20)
    assert server.returncode == 0


def test_size_report_shows_what_options_save(session_dir: Path, tmp_path: Path) -> None:
    full = record_session(open_session(session_dir), tmp_path / "full.rrd", RecordOptions())
    lean = record_session(
        open_session(session_dir),
        tmp_path / "lean.rrd",
        RecordOptions(diagnostics=False, decimate=2),
    )
    assert full.sizes == size_report(tmp_path / "full.rrd")
    assert any(f.startswith("fusion/") for f in full.sizes)
    assert not any(f.startswith("fusion/") for f in lean.sizes)
    assert lean.sizes["world/k0"] < full.sizes["world/k0"]  # half the frames
    assert lean.bytes < full.bytes


def test_connect_streams_to_a_running_viewer_server(session_dir: Path, tmp_path: Path) -> None:
    """record --connect sends to a running server (here a headless 'rerun --save' listening
    on loopback), which receives every frame."""
    port = _free_port()
    env = {**os.environ, "RERUN_ANALYTICS": "false"}
    saved = tmp_path / "received.rrd"
    server = subprocess.Popen(
        ["rerun", "--save", str(saved), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    try:
        time.sleep(3)  # let it bind
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        done = subprocess.run(
            [sys.executable, "-m", "kinlog.cli", "record", str(session_dir), "--connect", url],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
            check=False,
        )
        assert done.returncode == 0, done.stderr
        assert fused_frames_received(saved, 60, time.monotonic() + 30) == list(range(60))
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=20)
