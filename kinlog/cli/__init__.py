"""The ``kinlog`` command line: one module per command family, the shared options and the
one-line error contract in ``kinlog.cli.support``. ``kinlog.cli:main`` is the console
script's entry point."""

from kinlog.cli.app import app, main

__all__ = ["app", "main"]
