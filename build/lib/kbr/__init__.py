"""kbr: rebuild SlowTV/CribsTV, train KBR-style self-supervised depth models, evaluate them zero-shot.

The three parts install as sub-packages of this one: ``kbr.curate`` (the folder ``curate/`` of the repository),
``kbr.train`` (``train/``) and ``kbr.eval`` (``eval/``); ``pyproject.toml`` maps them with setuptools'
``package-dir``. Nothing else is installed at the top level, so a user's own ``train.py`` or ``eval.py`` never
shadows them. The ``kbr`` command is :mod:`kbr.cli`. docs/api.md shows the Python API.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kbr")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
