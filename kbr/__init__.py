"""kbr: rebuild SlowTV/CribsTV, train KBR-style self-supervised depth models, evaluate them zero-shot.

The three parts install as sub-packages of this one: ``kbr.curate`` (the folder ``curate/`` of the repository),
``kbr.train`` (``train/``) and ``kbr.eval`` (``eval/``); ``pyproject.toml`` maps them with setuptools'
``package-dir``. Nothing else is installed at the top level, so a user's own ``train.py`` or ``eval.py`` never
shadows them. The ``kbr`` command is :mod:`kbr.cli`. docs/api.md shows the Python API.
"""

__all__ = ["__version__"]


def __getattr__(name: str) -> str:
    """``__version__``, read when first asked for: importlib.metadata costs every ``kbr`` start-up ~0.06 s."""
    if name != "__version__":
        raise AttributeError(f"module 'kbr' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("kbr")
    except PackageNotFoundError:  # a source tree that was never installed
        value = "0+unknown"
    globals()["__version__"] = value
    return value
