"""Helpers of the executor tests: find and kill the worker decoding a video; compare two runs' indexes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path


def holders(path: Path) -> list[int]:
    """Pids of the processes that have `path` open."""
    target, pids = str(path.resolve()), []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") == target for fd in os.listdir(f"/proc/{pid}/fd")):
                pids.append(int(pid))
        except OSError:
            continue
    return pids


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def kill_worker(proc: subprocess.Popen, video: Path, frames_dir: Path, after_images: int = 20,
                marker: str = "ray::") -> int:
    """SIGKILL the process decoding `video` once it has written `after_images` images (mid-video).

    The process must be a worker (its command line holds `marker`), never the driver `proc` itself.
    """
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if len(list(frames_dir.rglob("*.jpg"))) >= after_images:
            workers = [p for p in holders(video) if p not in (os.getpid(), proc.pid)]
            if workers:
                assert marker in cmdline(workers[0]), cmdline(workers[0])
                os.kill(workers[0], signal.SIGKILL)
                return workers[0]
        time.sleep(0.01)
    raise AssertionError("the video finished before its worker could be killed")


def same_index(root_a: Path, root_b: Path, dataset: str, names=("videos", "frames")) -> None:
    """The Parquet tables under two roots are equal, up to the root itself inside error texts."""
    import pyarrow.parquet as pq

    for name in names:
        a = pq.read_table(root_a / dataset / "index" / f"{name}.parquet")
        b = pq.read_table(root_b / dataset / "index" / f"{name}.parquet")
        assert a.schema.equals(b.schema) and a.num_rows == b.num_rows, name
        if not a.equals(b):
            rows_a = [json.dumps(r, default=str).replace(str(root_a), "<root>") for r in a.to_pylist()]
            rows_b = [json.dumps(r, default=str).replace(str(root_b), "<root>") for r in b.to_pylist()]
            diff = [(x, y) for x, y in zip(rows_a, rows_b) if x != y]
            assert not diff, f"{name}.parquet differs: {diff[:2]}"
