"""Sources' joint positions placed in the global frame: one compiled pass per take.

Every reader of a session's sources (the fusion blocks, the mocap truth, the floor estimate,
calibration's pairs, the recorder's mocap) turns rows of an Arrow table into (n, J, 3)
float64 positions in another frame: pick the fused joints, widen float32 to float64, rotate,
shift, and leave the rows that have no source row as NaN. In numpy that is five passes over
the rows and five fresh arrays (a fancy index, a cast, a stacked matrix product, which numpy
runs as one small product per row, the shift and a masked scatter), about 0.6 ms per 1,000
rows of 25 joints, most of it holding the GIL. The loop below does it in one pass, writes
into the caller's array (a sensor's slice of a block's (n, S, J, 3)) and releases the GIL, so
a block is read beside the recorder's sending (`kinlog.session.blocks.ahead`).

The product is written out term by term, ``r[k, 0] x + r[k, 1] y + r[k, 2] z + t[k]`` in that
order, in float64, without fused multiply-adds: the same numbers on every machine (a BLAS
product's order of terms depends on the CPU it dispatches to).

numba is imported with the first placement (`place`), not with this module: opening a
session or asking the CLI for help does not pay for it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

Result = TypeVar("Result")


def place(
    points: np.ndarray,
    tracking: np.ndarray,
    joints: np.ndarray,
    rows: np.ndarray,
    transform: np.ndarray,
    positions: np.ndarray,
    tracking_out: np.ndarray,
) -> None:
    """Write source row i's joints into row ``rows[i]`` of ``positions`` and ``tracking_out``.

    ``points`` (m, J_source, 3) float32 and ``tracking`` (m, J_source) uint8 are the taken
    rows (`converters.schema.positions_array` / `tracking_array` of them); ``joints`` (J,)
    the source joint feeding each output joint; ``transform`` the 4x4 rigid transform into
    the output frame; ``positions`` (n, J, 3) float64 and ``tracking_out`` (n, J) uint8 the
    outputs (views are fine: a sensor's slice of a block), of which only the rows in
    ``rows`` are written."""
    if len(rows) != len(points) or len(rows) != len(tracking):
        raise ValueError(f"{len(rows)} target rows for {len(points)} source rows")
    # the compiled loop checks no index: what it reads and writes is checked here
    n_joints = len(joints)
    if points.shape[2:] != (3,) or tracking.shape != points.shape[:2]:
        raise ValueError(f"points {points.shape} and tracking {tracking.shape} do not match")
    if positions.shape[1:] != (n_joints, 3) or tracking_out.shape != positions.shape[:2]:
        raise ValueError(f"outputs {positions.shape} / {tracking_out.shape} for {n_joints} joints")
    if n_joints and not 0 <= np.min(joints) <= np.max(joints) < points.shape[1]:
        raise ValueError(f"joint index outside the source's {points.shape[1]} joints")
    if len(rows) and not 0 <= np.min(rows) <= np.max(rows) < len(positions):
        raise ValueError(f"target row outside the {len(positions)} output rows")
    _place(
        points,
        tracking,
        np.ascontiguousarray(joints, dtype=np.int64),
        np.ascontiguousarray(rows, dtype=np.int64),
        np.ascontiguousarray(transform[:3, :3], dtype=np.float64),
        np.ascontiguousarray(transform[:3, 3], dtype=np.float64),
        positions,
        tracking_out,
    )


def _place_rows(
    points: np.ndarray,
    tracking: np.ndarray,
    joints: np.ndarray,
    rows: np.ndarray,
    rot: np.ndarray,
    shift: np.ndarray,
    positions: np.ndarray,
    tracking_out: np.ndarray,
) -> None:
    """`place`'s loop: compiled by numba (nopython, nogil, cached on disk)."""
    for i in range(rows.shape[0]):
        r = rows[i]
        for j in range(joints.shape[0]):
            source = joints[j]
            x = np.float64(points[i, source, 0])
            y = np.float64(points[i, source, 1])
            z = np.float64(points[i, source, 2])
            for k in range(3):
                positions[r, j, k] = rot[k, 0] * x + rot[k, 1] * y + rot[k, 2] * z + shift[k]
            tracking_out[r, j] = tracking[i, source]


def lazily_compiled(function: Callable[..., Result]) -> Callable[..., Result]:
    """``function`` compiled by numba (nopython, nogil, cached on disk) at its first call, not
    before: numba is imported then, once per process, so importing the module that defines a
    kernel costs nothing (the recorder's `kinlog.record.derive` uses it too)."""
    compiled: list[Callable[..., Result]] = []

    def call(*args: Any) -> Result:
        if not compiled:
            numba = importlib.import_module("numba")
            compiled.append(numba.njit(cache=True, nogil=True)(function))
        return compiled[0](*args)

    return call


_place = lazily_compiled(_place_rows)
