"""The Dask side of curation: a local cluster or an existing scheduler."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager

import dask
from distributed import Client, LocalCluster

from kinlog.errors import KinlogError

WORKER_DEATH_RETRIES = 1
"""A task whose worker dies is retried on one other worker (local cluster), then an error."""


CONNECT_TIMEOUT = "10s"


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Client]:
    """A client on ``scheduler`` (an existing cluster), or on a new local cluster of
    ``workers`` single-threaded processes (default: one per CPU), closed on exit. The local
    scheduler's HTTP endpoint takes a free port, so runs side by side do not collide."""
    if scheduler is not None:
        if workers is not None:
            raise KinlogError("--workers sizes a local cluster; with --scheduler the cluster "
                              "has its own workers")  # fmt: skip
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as err:
            raise KinlogError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from err
        with client:
            yield client
        return
    n = (os.cpu_count() or 1) if workers is None else workers
    if n < 1:
        raise KinlogError(f"--workers must be at least 1, got {n}")
    with (
        dask.config.set({"distributed.scheduler.allowed-failures": WORKER_DEATH_RETRIES}),
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address="127.0.0.1:0",  # loopback only: the dashboard is unauthenticated
            silence_logs=logging.ERROR,
        ) as cluster,  # fmt: skip
        Client(cluster) as client,
    ):
        yield client
