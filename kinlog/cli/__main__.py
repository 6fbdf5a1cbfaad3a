"""``python -m kinlog.cli``: the same as the ``kinlog`` console script."""

from kinlog.cli.app import main

main()
