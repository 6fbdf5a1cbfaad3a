"""Composing ROS messages with rosbags' type store: every field not given set to its zero,
empty or default value, so writers (kinlog's ROS 2 export, the sample bag writer) name only
the fields they mean."""

from __future__ import annotations

from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys.store import Typestore

_NUMPY = {"byte": "uint8", "char": "uint8", "bool": "bool"}
"""ROS base types whose numpy dtype is not spelled like the ROS name."""


def compose_message(store: Typestore, typename: str, **values: Any) -> Any:
    """A message of ``typename`` with ``values``; every other field zero, empty or default."""
    fields = store.fielddefs[typename][1]
    return store.types[typename](
        **{name: values[name] if name in values else _default(store, desc) for name, desc in fields}
    )


def _default(store: Typestore, desc: tuple[Any, Any]) -> Any:
    kind, detail = desc
    if kind == Nodetype.NAME:
        return compose_message(store, detail)
    if kind == Nodetype.BASE:
        return {"string": "", "bool": False}.get(detail[0], 0)
    (sub_kind, sub), length = detail
    n = length if kind == Nodetype.ARRAY else 0
    if sub_kind == Nodetype.BASE and sub[0] != "string":
        return np.zeros(n, dtype=_NUMPY.get(sub[0], sub[0]))
    return [_default(store, (sub_kind, sub)) for _ in range(n)]
