"""Live paths of a recording: spawn a viewer, connect to one, serve over gRPC, or serve the
web viewer on loopback.

Every path fails fast with a `KinlogError` (one ``kinlog: error:`` line) instead of hanging:
``--connect`` probes the address before anything is logged, ``--serve`` probes its port with
a bind, ``--spawn`` hands the recording to ``rr.spawn`` (without it the SDK ignores the call:
no recording is active), and no flush waits longer than `FLUSH_TIMEOUT_S`.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote, urlparse

from kinlog.errors import KinlogError

if TYPE_CHECKING:
    import rerun as rr

VIEWER_PORT = 9876
"""The port a Rerun viewer listens on by default (``--spawn`` starts one there)."""
SERVE_PORT = 9877
"""Default port of ``--serve``: not the viewer's, so a running viewer does not collide."""
WEB_VIEWER_PORT = 9090
"""Default HTTP port of the web viewer (``--web``)."""
PROBE_TIMEOUT_S = 3.0
"""How long ``--connect`` waits for the address to answer before giving up."""
FLUSH_TIMEOUT_S = 30.0
"""Longest wait for the sinks to take the last data (a viewer that went away)."""
VIEWER_ENV = "KINLOG_VIEWER"
"""Environment variable naming the executable ``--spawn`` starts instead of ``rerun`` (a
stand-in such as a script running ``rerun --save OUT.rrd "$@"`` tests the path headless)."""


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether ``port`` can be bound on ``host`` now (what a server is about to do)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def probe(url: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Raise a one-line `KinlogError` unless something accepts TCP connections at ``url``'s
    host and port (a Rerun URL such as ``rerun+http://127.0.0.1:9876/proxy``)."""
    parsed = urlparse(url)
    if not parsed.scheme.startswith("rerun") or parsed.hostname is None:
        raise KinlogError(
            f"--connect {url}: not a Rerun URL; give e.g. rerun+http://127.0.0.1:9876/proxy"
        )
    port = parsed.port or (443 if parsed.scheme.endswith("https") else 80)
    try:
        with socket.create_connection((parsed.hostname, port), timeout=timeout_s):
            pass
    except OSError as err:
        raise KinlogError(
            f"--connect {url}: nothing answers at {parsed.hostname}:{port} "
            f"({err.strerror or err}); start a viewer there (rerun --port {port}) or use --spawn"
        ) from None


@dataclass
class LiveOptions:
    """Where else the recording goes while it is made: a viewer spawned here, a running
    viewer at a URL, or a gRPC server on loopback that viewers join (even late: it buffers)."""

    spawn: bool = False
    connect: str | None = None
    serve: bool = False
    port: int | None = None  # --spawn: VIEWER_PORT, --serve: SERVE_PORT
    viewer: str | None = None  # executable --spawn starts (default: $KINLOG_VIEWER or rerun)

    @property
    def any(self) -> bool:
        """Whether any live sink is asked for."""
        return self.spawn or self.serve or self.connect is not None

    @property
    def spawn_port(self) -> int:
        """The port the spawned viewer listens on."""
        return self.port or VIEWER_PORT

    @property
    def serve_port(self) -> int:
        """The port ``--serve`` binds on loopback."""
        return self.port or SERVE_PORT

    def check(self) -> None:
        """Fail now, in one line, where a live path cannot work: a ``--connect`` address
        that does not answer, a ``--serve`` port already taken, ``--spawn`` and ``--serve``
        on one port, or no viewer executable to spawn."""
        if self.spawn and self.serve and self.port is not None:
            raise KinlogError("--spawn and --serve cannot share one --port; drop --port")
        if self.connect is not None:
            probe(self.connect)
        if self.serve and not port_is_free(self.serve_port):
            raise KinlogError(
                f"--serve: port {self.serve_port} on 127.0.0.1 is taken (a running viewer?); "
                "pick another with --port"
            )
        if self.spawn and self._viewer() is None:
            raise KinlogError("--spawn: no 'rerun' executable on PATH (pip install rerun-sdk)")

    def _viewer(self) -> str | None:
        chosen = self.viewer or os.environ.get(VIEWER_ENV)
        return chosen if chosen else shutil.which("rerun")

    def start(self, rec: rr.RecordingStream) -> None:
        """Start the viewer for ``--spawn`` (it blocks until the viewer listens; an already
        running viewer on the port is reused)."""
        if not self.spawn:
            return
        import rerun as rr

        try:
            rr.spawn(
                port=self.spawn_port,
                connect=False,
                recording=rec,
                executable_path=self._viewer(),
                hide_welcome_screen=True,
            )
        except Exception as err:  # the SDK raises RuntimeError with the OS reason
            raise KinlogError(f"--spawn: could not start the viewer: {err}") from None

    def sinks(self) -> list[rr.GrpcSink | rr.GrpcServerSink | rr.FileSink]:
        """The Rerun sinks for these options (after `check` and `start`)."""
        import rerun as rr

        sinks: list[rr.GrpcSink | rr.GrpcServerSink | rr.FileSink] = []
        if self.spawn:
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{self.spawn_port}/proxy"))
        if self.connect is not None:
            sinks.append(rr.GrpcSink(self.connect))
        if self.serve:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=self.serve_port))
        return sinks


def serve_until_interrupted(port: int) -> None:
    """Keep the recording stream, and with it the gRPC server, alive until Ctrl-C."""
    print(
        f"serving on rerun+http://127.0.0.1:{port}/proxy (connect with: rerun --connect "
        f"rerun+http://127.0.0.1:{port}/proxy); Ctrl-C to stop",
        file=sys.stderr,
        flush=True,
    )
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass


def has_display() -> bool:
    """Whether a native viewer window can open here (macOS and Windows always can)."""
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def web_url(web_port: int, grpc_port: int) -> str:
    """The address to open in a browser: the web viewer, told where its data is."""
    data = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return f"http://127.0.0.1:{web_port}/?url={data}"


def serve_web_viewer(
    recording: Path, web_port: int = WEB_VIEWER_PORT, grpc_port: int | None = None
) -> int:
    """Serve ``recording`` with Rerun's web viewer on loopback only (the SDK's
    ``serve_web_viewer`` binds every interface) until Ctrl-C; prints the URL. Returns the
    viewer's exit code (0 after Ctrl-C)."""
    grpc_port = grpc_port or SERVE_PORT
    for port, what in ((web_port, "--web-port"), (grpc_port, "--port")):
        if not port_is_free(port):
            raise KinlogError(f"--web: port {port} on 127.0.0.1 is taken; pick another with {what}")
    command = [
        sys.executable, "-m", "rerun", str(recording), "--web-viewer", "--bind", "127.0.0.1",
        "--web-viewer-port", str(web_port), "--port", str(grpc_port),
    ]  # fmt: skip
    env = {**os.environ, "BROWSER": "true"}  # serve only; opening a browser is the user's call
    # its own process group: `python -m rerun` runs the viewer binary as a child and does
    # not pass a SIGTERM on, so the whole group is stopped at the end
    viewer = subprocess.Popen(
        command,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 30
        while port_is_free(web_port) and viewer.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        if viewer.poll() is not None:
            raise KinlogError(f"--web: the web viewer exited with code {viewer.returncode}")
        print(
            f"web viewer on {web_url(web_port, grpc_port)} (loopback only); Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        _stop_group(viewer)
    return 0


def _stop_group(process: subprocess.Popen[bytes]) -> None:
    """Stop a child started with its own session and everything in its process group:
    SIGINT (the viewer's Ctrl-C), then SIGTERM, then SIGKILL, a few seconds apart."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            break
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            continue
        try:  # the wrapper is gone; its viewer child may not be
            os.killpg(process.pid, 0)
        except ProcessLookupError:
            break
