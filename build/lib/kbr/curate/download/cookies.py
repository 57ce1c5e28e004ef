"""The private copies of ``--cookies`` that each yt-dlp run gets, and the sweep of those a killed run left.

yt-dlp writes its cookie jar back to the file it was given; so each download gets its own copy (mode 0600) in
the temp folder, deleted on exit. A ``kill -9`` skips that deletion: the copy's name carries its process id
(``kbr-cookies-<pid>-*.txt``), and the next run deletes the copies of dead processes (`sweep_cookie_copies`).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from kbr.curate.util import pid_alive

COOKIE_PREFIX = "kbr-cookies-"  # + "<pid>-": the private copies in the temp folder, swept once their process died


def sweep_cookie_copies(folder: str | None = None) -> int:
    """Delete the private cookie copies (`private_cookies`) that killed runs left in the temp folder.

    Only names of our own form (``kbr-cookies-<pid>-<random>.txt``, what :func:`private_cookies` makes) are
    candidates; a copy whose pid is alive, or that another user owns, is left alone, and so is any other file that
    merely starts with the prefix (it could be the user's). Returns how many went.
    """
    n = 0
    for p in Path(folder or tempfile.gettempdir()).glob(f"{COOKIE_PREFIX}*.txt"):
        head = p.name[len(COOKIE_PREFIX):].partition("-")[0]
        try:
            mine = p.lstat().st_uid == os.getuid()
        except OSError:
            continue
        if mine and head.isdigit() and int(head) != os.getpid() and not pid_alive(int(head)):
            p.unlink(missing_ok=True)
            n += 1
    return n


@contextmanager
def private_cookies(path: str | None) -> Iterator[str | None]:
    """A private copy (mode 0600, deleted on exit, even on failure) of the cookies file `path`, or None.

    yt-dlp writes its cookie jar back to the file when a downloader closes: given the copy, the user's
    exported browser cookies stay as they were, and concurrent workers do not race on one file.
    """
    if path is None:
        yield None
        return
    fd, copy = tempfile.mkstemp(prefix=f"{COOKIE_PREFIX}{os.getpid()}-", suffix=".txt")  # O_EXCL, mode 0600
    try:
        with os.fdopen(fd, "wb") as dst, open(path, "rb") as src:
            shutil.copyfileobj(src, dst)
        yield copy
    finally:
        Path(copy).unlink(missing_ok=True)
