"""Live paths of a recording: spawn a viewer, connect to one, or serve over gRPC."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import rerun as rr


@dataclass
class LiveOptions:
    """Where else the recording goes while it is made: a viewer spawned here, a running
    viewer at a URL, or a gRPC server on loopback that viewers join (even late: it buffers)."""

    spawn: bool = False
    connect: str | None = None
    serve: bool = False
    port: int = 9876

    @property
    def any(self) -> bool:
        """Whether any live sink is asked for."""
        return self.spawn or self.serve or self.connect is not None

    def sinks(self) -> list[object]:
        """The Rerun sinks for these options (spawning the viewer if asked)."""
        sinks: list[object] = []
        if self.spawn:
            rr.spawn(port=self.port, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{self.port}/proxy"))
        if self.connect is not None:
            sinks.append(rr.GrpcSink(self.connect))
        if self.serve:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=self.port))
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
