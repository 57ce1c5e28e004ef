"""The run's log file: what the decoding libraries say while a stage works, kept out of the progress bars.

PySceneDetect warns through Python logging (``pyscenedetect``: ``Timestamps went backwards ...``), and FFmpeg
prints its own (``[h264 @ 0x...] error while decoding MB ...``) on file descriptor 2. Both would interleave
with the progress bars. Under `library_log` PySceneDetect's messages go to the run's log file
(``<root>/<dataset>/report/curate.log``), and under `ffmpeg_log` FFmpeg's warnings and errors do; with ``-v``
both go to stderr instead (PySceneDetect's to the log as well).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOG_NAME = "curate.log"  # under <root>/<dataset>/report/
LIBRARY_LOGGERS = ("pyscenedetect",)


@contextmanager
def library_log(path: Path | None, verbose: bool = False) -> Iterator[None]:
    """Send PySceneDetect's messages to the log file `path` (and to stderr when `verbose`) for the block."""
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
    try:
        yield
    finally:
        for lg, propagate, own in saved:
            lg.propagate, lg.handlers = propagate, own
        for h in handlers:
            h.close()


@contextmanager
def ffmpeg_log(path: Path | None, verbose: bool = False) -> Iterator[None]:
    """FFmpeg's warnings and errors for the block: into the log file `path`, or on stderr when `verbose`.

    FFmpeg prints them itself, with its default log callback on file descriptor 2: PyAV's Python callback can
    deadlock a threaded decoder. Without ``-v`` descriptor 2 is the log file for the block (opened for appending),
    and Python's `sys.stderr`, when it wrote to descriptor 2, is moved to a copy of the terminal's, so the progress
    bars and error lines stay on the terminal and only what C code prints goes to the log. Worker processes forked
    in the block inherit both. Outside the block PyAV's default holds again: FFmpeg prints nothing. (Ray workers
    are not forked from the run: each Ray task enters the block itself, `curate.ray_executor._logged`.)
    """
    import av.logging

    log_fd = saved = None
    if not verbose and path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            log_fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            os.write(log_fd, f"{time.strftime('%Y-%m-%d %H:%M:%S')} pid {os.getpid()} FFmpeg's messages "
                             "follow, as it prints them\n".encode())
        except OSError:  # a full or read-only disk: the messages are dropped, the work goes on
            log_fd = None
    old_stderr = sys.stderr
    if log_fd is not None:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError, AttributeError):  # no descriptor 2 (``2>&-``) or no stderr: nothing to move
            os.close(log_fd)
            log_fd = None
        else:
            if _fileno(old_stderr) == 2:
                sys.stderr = os.fdopen(os.dup(saved), "w", buffering=1, encoding=old_stderr.encoding,
                                       errors=old_stderr.errors)
            os.dup2(log_fd, 2)
            os.close(log_fd)
    if verbose or log_fd is not None:
        av.logging.restore_default_callback()
        av.logging.set_libav_level(av.logging.WARNING)
    try:
        yield
    finally:
        av.logging.set_level(None)  # PyAV's default: nothing printed
        av.logging.set_libav_level(av.logging.INFO)  # (libav's own default level)
        if saved is not None:
            if sys.stderr is not old_stderr:
                sys.stderr.close()
                sys.stderr = old_stderr
            os.dup2(saved, 2)
            os.close(saved)


def _fileno(stream) -> int | None:
    try:
        return stream.fileno()
    except (AttributeError, OSError, ValueError):  # pytest's and typer's capture streams have none
        return None
