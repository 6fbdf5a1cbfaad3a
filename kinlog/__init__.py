"""kinlog: multi-sensor skeleton capture, from capture files to fused, logged recordings.

The notebook API (``kinlog.api``; the README's "From Python"): ``kinlog.open_session(DIR)``
gives a `Capture`, whose ``fuse(method)`` returns the fused state as named arrays in memory
(`FusedResult`, with ``to_arrow()`` and ``to_pandas()``), ``run(methods)`` streams every
method's results a block of grid frames at a time, ``evaluate()`` scores methods against the
mocap and ``record(path)`` writes a Rerun recording. Nothing is written to disk unless a
call says so.

Importing ``kinlog`` is light: the session machinery (numpy, pyarrow, scipy) loads on first
use of one of these names.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from kinlog.api import Capture, create_session, open_session
    from kinlog.io.result import FusedResult
    from kinlog.session.directory import SessionBlock

_LAZY = {
    "Capture": "kinlog.api",
    "open_session": "kinlog.api",
    "create_session": "kinlog.api",
    "FusedResult": "kinlog.io.result",
    "SessionBlock": "kinlog.session.directory",
}

__all__ = ["Capture", "FusedResult", "SessionBlock", "create_session", "open_session"]


def __getattr__(name: str) -> Any:
    """Load a public name's module on first use (PEP 562), so ``import kinlog`` stays fast."""
    target = _LAZY.get(name)
    if target is None:
        raise AttributeError(f"module 'kinlog' has no attribute {name!r}")
    value = getattr(import_module(target), name)
    globals()[name] = value
    return value
