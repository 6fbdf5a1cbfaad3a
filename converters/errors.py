"""The one error class of the converters package.

Every malformed input raises :class:`ConversionError`, which names the file, the place in it
(line or record) and what was wrong, so a user can open the file at that spot. Lower-level
exceptions (``ValueError`` from parsing, ``pyarrow.ArrowInvalid``, ``OSError``) are re-raised
as this class with ``from err``.
"""

from __future__ import annotations

from pathlib import Path


class ConversionError(Exception):
    """A file could not be read or written as the format it claims to be.

    ``str(error)`` is one line: ``<file>:<where>: <what>``, the form the CLI prints.
    """

    def __init__(self, path: str | Path | None, message: str, where: str | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.where = where
        # One line whatever a library's message holds (rosbags quotes whole definitions).
        self.message = " ".join(message.split())
        parts = [str(self.path)] if self.path is not None else []
        if where:
            parts.append(where)
        parts.append(self.message)
        super().__init__(": ".join(parts))
