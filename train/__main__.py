"""``python -m train``: the same commands as ``kbr train``."""

from train.cli import app

app()
