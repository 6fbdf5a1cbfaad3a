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
from kinlog.errors import KinlogError
from kinlog.record.live import FLUSH_TIMEOUT_S, port_is_free
from kinlog.record.recorder import RecordOptions, delivered, record_session, size_report
from kinlog.session.directory import create_session, open_session
from kinlog.simulate.samples import wave_motion, write_kinect_csv

IMPORTER = shutil.which("rerun-importer-kinlog")
ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "RERUN_ANALYTICS": "false", "PYTHONPATH": str(ROOT)}
"""Child processes run this tree's kinlog (the editable install may point elsewhere)."""



def interruptible() -> None:
    """In a child about to start: Ctrl-C (SIGINT) back to its default. A shell without job
    control starts background jobs with SIGINT ignored, and children inherit that, so a test
    run from such a job (a CI script, ``cmd &``) could not stop its servers with SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def kinlog(*args: str, timeout: float = 120, env: dict[str, str] | None = None):
    """Run ``python -m kinlog.cli ARGS`` of this tree to completion, with a bound."""
    return subprocess.run(
        [sys.executable, "-m", "kinlog.cli", *args],
        capture_output=True,
        text=True,
        env=env or ENV,
        cwd=ROOT,
        timeout=timeout,
        check=False,
    )


def one_error_line(stderr: str) -> str:
    """The failure contract: stderr is exactly one ``kinlog: error:`` line."""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kinlog: error: "), stderr
    return lines[0]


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
    env = ENV
    server = subprocess.Popen(
        preexec_fn=interruptible,
        args=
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
        cwd=ROOT,
    )
    try:
        line = ""
        deadline = time.monotonic() + 60
        while "serving on" not in line and time.monotonic() < deadline:
            line = server.stderr.readline() if server.stderr else ""
        assert "serving on" in line, line
        saved = tmp_path / "client.rrd"
        client = subprocess.Popen(
        preexec_fn=interruptible,
        args=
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
    env = ENV
    saved = tmp_path / "received.rrd"
    server = subprocess.Popen(
        preexec_fn=interruptible,
        args=
        ["rerun", "--save", str(saved), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    try:
        time.sleep(3)  # let it bind
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        done = kinlog("record", str(session_dir), "--connect", url)
        assert done.returncode == 0, done.stderr
        assert fused_frames_received(saved, 60, time.monotonic() + 30) == list(range(60))
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=20)


def test_spawn_starts_a_viewer_and_streams_to_it(session_dir: Path, tmp_path: Path) -> None:
    """record --spawn starts the viewer (here a stand-in: rerun --save under the arguments
    rr.spawn passes, named by KINLOG_VIEWER) before logging, and the viewer gets every
    frame; the command returns instead of hanging."""
    saved, pidfile = tmp_path / "spawned.rrd", tmp_path / "viewer.pid"
    standin = tmp_path / "viewer.sh"
    quiet = ">/dev/null 2>&1"  # a detached viewer keeping our pipes would hold run() open
    standin.write_text(f'#!/bin/sh\necho $$ > {pidfile}\nexec rerun --save {saved} "$@" {quiet}\n')
    standin.chmod(0o755)
    port = _free_port()
    try:
        done = kinlog("record", str(session_dir), "--spawn", "--port", str(port),
                      env={**ENV, "KINLOG_VIEWER": str(standin)}, timeout=90)  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert pidfile.exists(), "the viewer was never started"
        assert fused_frames_received(saved, 60, time.monotonic() + 30) == list(range(60))
    finally:
        if pidfile.exists():
            os.kill(int(pidfile.read_text()), signal.SIGINT)


def test_connect_to_nothing_fails_fast_in_one_line(session_dir: Path) -> None:
    port = _free_port()  # nothing listens there
    start = time.monotonic()
    done = kinlog("record", str(session_dir), "--connect",
                  f"rerun+http://127.0.0.1:{port}/proxy", timeout=30)  # fmt: skip
    assert time.monotonic() - start < 15
    assert done.returncode == 1
    assert f"127.0.0.1:{port}" in one_error_line(done.stderr)


def test_serve_on_a_taken_port_names_it_in_one_line(session_dir: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = kinlog("record", str(session_dir), "--serve", "--port", str(port), timeout=30)
    assert done.returncode == 1
    assert f"port {port}" in one_error_line(done.stderr)


def test_view_without_a_display_points_to_web(session_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "v.rrd"
    record_session(open_session(session_dir), out, RecordOptions(diagnostics=False))
    env = {k: v for k, v in ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = kinlog("view", str(out), env=env, timeout=30)
    assert done.returncode == 1 and "--web" in one_error_line(done.stderr)


def test_view_web_serves_the_web_viewer_on_loopback(session_dir: Path, tmp_path: Path) -> None:
    import urllib.request

    out = tmp_path / "w.rrd"
    record_session(open_session(session_dir), out, RecordOptions(diagnostics=False))
    web, grpc = _free_port(), _free_port()
    viewer = subprocess.Popen(
        preexec_fn=interruptible,
        args=
        [sys.executable, "-m", "kinlog.cli", "view", str(out), "--web",
         "--web-port", str(web), "--port", str(grpc)],
        stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT,
    )  # fmt: skip
    try:
        line, deadline = "", time.monotonic() + 60
        while "web viewer on" not in line and time.monotonic() < deadline:
            line = viewer.stderr.readline() if viewer.stderr else ""
        assert f"http://127.0.0.1:{web}/?url=" in line, line
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as page:
            assert page.status == 200
    finally:
        viewer.send_signal(signal.SIGINT)
        viewer.wait(timeout=20)
    # Ctrl-C stopped the viewer binary too, not only its Python wrapper: the ports are free
    deadline = time.monotonic() + 15
    while not (port_is_free(web) and port_is_free(grpc)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert port_is_free(web) and port_is_free(grpc)


def test_a_viewer_that_stops_reading_is_one_error_not_a_hang() -> None:
    """Every wait for the sinks (before each chunk of frames, and at the end) gives up after
    FLUSH_TIMEOUT_S with a kinlog error that says so, not the SDK's exception."""

    class Stuck:
        def flush(self, timeout_sec: float) -> None:
            assert timeout_sec == FLUSH_TIMEOUT_S
            raise TimeoutError("flush timed out")

    with pytest.raises(KinlogError, match=f"not delivered within {FLUSH_TIMEOUT_S:g} s"):
        delivered(Stuck())  # type: ignore[arg-type]
