"""The run's log file: what the decoding libraries say while a stage works, kept out of the progress bars.

PySceneDetect warns through Python logging (``pyscenedetect``: ``Timestamps went backwards ...``), and its PyAV
backend, unless told otherwise, gives FFmpeg back its own printing to stderr (``[mpeg4 @ 0x...] ...``). Both
would interleave with the progress bars. Under `library_log` PySceneDetect's messages go to the run's log file
(``<root>/<dataset>/report/curate.log``), and FFmpeg's are not printed; with ``-v`` both go to stderr as well.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOG_NAME = "curate.log"  # under <root>/<dataset>/report/
LIBRARY_LOGGERS = ("pyscenedetect",)


@contextmanager
def library_log(path: Path | None, verbose: bool = False) -> Iterator[None]:
    """Send the decoding libraries' messages to the log file `path` (and to stderr when `verbose`) for the block.

    FFmpeg's own messages are printed (stderr) only when `verbose`: passing them through PyAV's Python callback
    instead can deadlock a threaded decoder, so without ``-v`` they are left off, as PyAV leaves them.
    """
    import scenedetect  # noqa: F401  (its import resets the handlers of its logger: done first, not inside the block)

    handlers: list[logging.Handler] = []
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            handlers.append(logging.FileHandler(path, delay=True))
        except OSError:  # a full or read-only disk: the messages are dropped, the work goes on
            pass
    if verbose:
        handlers.append(logging.StreamHandler(sys.stderr))
    handlers = handlers or [logging.NullHandler()]  # (no handler at all: Python's last resort prints them)
    fmt = logging.Formatter(f"%(asctime)s pid {os.getpid()} %(name)s %(levelname)s: %(message)s")
    loggers = [logging.getLogger(name) for name in LIBRARY_LOGGERS]
    saved = [(lg, lg.propagate, lg.handlers) for lg in loggers]  # (PySceneDetect may add its own stderr handler)
    for h in handlers:
        h.setFormatter(fmt)
    for lg in loggers:
        lg.propagate, lg.handlers = False, list(handlers)
    if verbose:
        import av.logging

        av.logging.restore_default_callback()
    try:
        yield
    finally:
        for lg, propagate, own in saved:
            lg.propagate, lg.handlers = propagate, own
        for h in handlers:
            h.close()
