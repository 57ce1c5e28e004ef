"""Small file helpers shared by every stage: durable atomic writes, checksums, temp sweeps and the run lock."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import socket
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

TMP_MARK = ".tmp-"
LOCK = ".lock"  # ``<root>/<dataset>/.lock``: held (flock) by the one run working on that dataset


def redact_url(text: str) -> str:
    """``text`` with the password of any ``scheme://user:password@host`` in it replaced by ``***``.

    Records, indexes and ``index/config.json`` are world-readable in folders people share: a URL or ``--proxy``
    with credentials must not land there.
    """
    return re.sub(r"(\w[\w+.-]*://[^/@:\s]*):[^/@\s]*@", r"\1:***@", text)


DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS})


def disk_error(e: BaseException) -> bool:
    """Whether `e` is the disk's fault (full, over quota, read-only, failing), not the video's or a bug's."""
    return isinstance(e, OSError) and e.errno in DISK_ERRNOS


def tmp_name(path: Path) -> Path:
    """A sibling temporary name for `path`; the marker and pid let a later run sweep leftovers of dead runs."""
    return path.with_name(f"{TMP_MARK}{os.getpid()}-{path.name}")


def fsync_dir(folder: Path) -> None:
    """Make the entries of `folder` (a rename into it) durable; a no-op where directories cannot be synced."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a directory
        pass
    finally:
        os.close(fd)


def commit(tmp: Path, path: Path) -> None:
    """Rename the finished temporary file `tmp` over `path` durably: fsync the file, rename, fsync the folder.

    After a power loss `path` is the old file or the new one, never an empty or partial one.
    """
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a reader (or a reboot) sees the old file or the new one, never half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:  # a full disk: no (zero-byte) temporary file stays behind
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    fsync_dir(path.parent)


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write `obj` to `path` as indented, key-sorted JSON, by temporary name, fsync and rename."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode())


def read_json(path: Path) -> Any | None:
    """The parsed file, or None when it is missing or unreadable (a torn write from another tool)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask: a container's or ``taskset``'s share), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def worker_count(jobs: int, n_items: int) -> int:
    """The processes or threads ``--jobs`` gives over `n_items`: never more than the items or the usable CPUs."""
    return max(1, min(jobs, n_items, usable_cpus()))


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return False
    return True


def tmp_pid(name: str) -> int | None:
    """The pid in a temporary name made by `tmp_name` (``.tmp-<pid>-<name>``), or None."""
    head = name[len(TMP_MARK):].partition("-")[0] if name.startswith(TMP_MARK) else ""
    return int(head) if head.isdigit() else None


def sweep_tmp(folder: Path) -> int:
    """Delete the temporary files that dead runs left under `folder`; returns how many.

    A file whose name carries the pid of a live process other than this one is left alone. Call it with
    the dataset's `run_lock` held, so that no other run of ours can be writing there.
    """
    n = 0
    if folder.exists():
        for p in folder.rglob(f"{TMP_MARK}*"):
            pid = tmp_pid(p.name)
            if p.is_file() and (pid is None or pid == os.getpid() or not pid_alive(pid)):
                p.unlink(missing_ok=True)
                n += 1
    return n


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of the file, read `chunk` bytes at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def file_stamp(path: Path) -> list[int]:
    """(size, mtime_ns): a cheap fingerprint that tells when a checksum must be recomputed."""
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


# -- one run per dataset at a time ---------------------------------------------------------------------------


class LockError(RuntimeError):
    """The dataset's run lock cannot be taken; the message is one line."""


class LockHeld(LockError):
    """Another run holds the dataset's lock."""


_HELD: set[int] = set()  # lock descriptors of this process


# A forked pool worker keeps its copy of the lock descriptor: flock belongs to the open file, so the lock stays
# held while the driver *or any of its workers* lives, and a rerun cannot start beside a worker of a killed run.
# Workers die with their driver (`die_with_parent`); a helper process that writes nothing (the download limiter's
# manager) lets go of its copy (`release_inherited_locks`).


def release_inherited_locks() -> None:
    """Close this process's copies of the run lock (a forked helper that must not keep the dataset locked)."""
    for fd in _HELD:
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


def die_with_parent(parent: int) -> None:
    """Make this forked process die when its parent `parent` does, however the parent dies (kill -9 included).

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; elsewhere a daemon thread that watches the parent pid. A
    parent that died before this call ends the process at once.
    """
    import signal
    import threading

    done = False
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            done = libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0  # 1: PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            done = False
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)
    if not done:
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, name="kbr-parent-watch", daemon=True).start()


def _lock_folder(data_dir: Path, path: Path, wait: bool, on_wait: Callable[[str], None] | None) -> int | None:
    """Hold ``flock`` on the folder `data_dir` as well as on its lock file `path`; the folder's fd.

    The lock file can be deleted while a run holds it (by hand, by a sweep); a second run would then create a
    new file and lock that. The folder cannot go while it holds the dataset, so its lock is the one that stays.
    Where folders cannot be locked (NFS emulates flock with fcntl locks, which need a file open for writing),
    the lock file alone holds. None then.

    Raises:
        LockHeld: another run holds the folder (its lock file was deleted), and `wait` is false.
    """
    import fcntl

    try:
        dfd = os.open(data_dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return None
    try:
        fcntl.flock(dfd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        msg = (f"another kbr curate run holds {data_dir} (pid unknown: the lock file {path} was deleted while it "
               "ran)")
        if not wait:
            os.close(dfd)
            raise LockHeld(f"{msg}: wait for it to finish, or pass --wait to start when it does") from None
        if on_wait is not None:
            on_wait(f"waiting: {msg}")
        fcntl.flock(dfd, fcntl.LOCK_EX)
    except OSError:  # folders cannot be locked here
        os.close(dfd)
        return None
    _HELD.add(dfd)
    return dfd


def _holder(fd: int, tries: int = 40) -> str:
    """``pid N, started T`` of the run holding the lock behind `fd`, read from the lock file."""
    info: dict = {}
    for _ in range(tries):  # the holder writes its pid right after it got the lock: give it a moment
        try:
            info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        except (OSError, ValueError):
            info = {}
        if isinstance(info, dict) and isinstance(info.get("pid"), int) and (
                info.get("host") != socket.gethostname() or pid_alive(info["pid"])):
            break
        time.sleep(0.05)
    if not isinstance(info, dict) or not isinstance(info.get("pid"), int):
        return "pid unknown"
    host = f" on {info['host']}" if info.get("host") not in (None, socket.gethostname()) else ""
    return f"pid {info['pid']}{host}, started {info.get('started', '?')}"


@contextmanager
def run_lock(data_dir: Path, wait: bool = False, on_wait: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold the exclusive lock ``<data_dir>/.lock`` (``fcntl.flock``) for the duration of the block.

    The OS releases it when this process dies, however it dies; the file itself stays and holds the pid
    and start time of the last run that took it. The folder `data_dir` itself is locked too, so a lock file
    deleted (or replaced) while a run holds it lets no second run in (`_lock_folder`).

    Args:
        data_dir: ``<root>/<dataset>``.
        wait: when another run holds it, wait for that run instead of failing.
        on_wait: called once with a one-line message before waiting.

    Yields:
        The lock file's path.

    Raises:
        LockHeld: another run holds it and `wait` is false.
        LockError: the lock file cannot be created (the root is not writable).
    """
    import fcntl

    path = Path(data_dir) / LOCK
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise LockError(f"cannot create the run lock {path}: {e.strerror or e}") from None
    folder = None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            who = _holder(fd)
            if not wait:
                raise LockHeld(f"another kbr curate run ({who}) holds {data_dir}: wait for it to finish, or pass "
                               "--wait to start when it does") from None
            if on_wait is not None:
                on_wait(f"waiting for another kbr curate run ({who}) to release {data_dir}")
            fcntl.flock(fd, fcntl.LOCK_EX)
        _HELD.add(fd)
        folder = _lock_folder(Path(data_dir), path, wait, on_wait)
        stamp = {"pid": os.getpid(), "host": socket.gethostname(),
                 "started": datetime.now().astimezone().isoformat(sep=" ", timespec="seconds")}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(stamp) + "\n").encode(), 0)
        except OSError:  # a full disk: the lock holds all the same, only its holder's name is missing
            pass
        yield path
    finally:
        for held in (fd, folder):
            if held is not None:
                _HELD.discard(held)
                os.close(held)  # releases the lock
