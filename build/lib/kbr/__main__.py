"""``python -m kbr``: the same commands as the ``kbr`` console script."""

from kbr.cli import main

main()
