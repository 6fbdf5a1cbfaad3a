"""kinlog: multi-sensor skeleton capture, from capture files to fused, logged recordings.

The notebook API (see the README's "From Python"): ``kinlog.open_session(DIR)`` gives a
`Session`; ``session.fuse_all(method)`` returns the fused state as named arrays in memory,
``session.run(methods)`` streams every method's results a block of grid frames at a time,
``kinlog.evaluate_sessions`` scores methods against mocap and ``kinlog.record_session`` writes
a Rerun recording. Nothing is written to disk unless a call says so.

Importing ``kinlog`` is light: the session machinery (numpy, pyarrow, scipy) loads on first
use of one of these names.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from kinlog.evaluate.run import evaluate as evaluate_sessions
    from kinlog.record.recorder import record_session
    from kinlog.session.directory import (
        FusedResult,
        Session,
        SessionBlock,
        create_session,
        open_session,
    )

_LAZY = {
    "Session": "kinlog.session.directory",
    "SessionBlock": "kinlog.session.directory",
    "FusedResult": "kinlog.session.directory",
    "create_session": "kinlog.session.directory",
    "open_session": "kinlog.session.directory",
    "evaluate_sessions": ("kinlog.evaluate.run", "evaluate"),
    "record_session": "kinlog.record.recorder",
}

__all__ = [
    "FusedResult",
    "Session",
    "SessionBlock",
    "create_session",
    "evaluate_sessions",
    "open_session",
    "record_session",
]


def __getattr__(name: str) -> Any:
    """Load a public name's module on first use (PEP 562), so ``import kinlog`` stays fast."""
    target = _LAZY.get(name)
    if target is None:
        raise AttributeError(f"module 'kinlog' has no attribute {name!r}")
    module, attr = target if isinstance(target, tuple) else (target, name)
    value = getattr(import_module(module), attr)
    globals()[name] = value
    return value
