"""Fusion configs as TOML files (``fusion`` knows no files; this is its loader and saver).

A config file holds the ``FusionConfig`` fields at top level or under a ``[fusion]`` table;
missing fields take the defaults, unknown ones are refused by ``FusionConfig.from_dict``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import tomli_w

from converters.arrow_file import atomic_path
from fusion import FusionConfig
from kinlog.errors import KinlogError


def load_config(path: Path) -> FusionConfig:
    """The fusion config in ``path`` (TOML)."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise KinlogError(f"{path}: cannot read fusion config: {err}") from err
    return FusionConfig.from_dict(doc.get("fusion", doc))


def save_config(config: FusionConfig, path: Path) -> None:
    """Write ``config`` as TOML under ``[fusion]``, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(tomli_w.dumps({"fusion": config.to_dict()}))
