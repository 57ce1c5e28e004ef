"""``python -m kbr.train``: the same commands as ``kbr train``."""

from kbr.train.cli import app

app()
