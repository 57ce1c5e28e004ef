"""The executor layer without Ray: resource requests, option parsing, and the local pool's worker deaths."""

from __future__ import annotations

import subprocess
import sys

import pytest

from kbr.curate.executor import GiB, LocalExecutor, Resources, parse_resources
from kbr.curate.frames import FrameTask
from kbr.curate.ray_executor import ray_request
from tests.helpers import REPO, curate, kill_worker, same_index, tables

LARGEST = {"CPU": 2.0, "memory": 16 * GiB, "GPU": 0.0}


def test_requests_are_cut_to_the_largest_node():
    opts, clamped = ray_request(Resources(cpus=4, memory_gb=8, gpus="auto"), LARGEST, gpu_usable=True)
    assert opts == {"num_cpus": 2.0, "memory": 8 * GiB, "num_gpus": 0.0} and clamped  # cpus cut; auto GPU: none
    opts, clamped = ray_request(Resources(cpus=0.5, memory_gb=0.5), LARGEST, gpu_usable=False)
    assert opts == {"num_cpus": 0.5, "memory": GiB // 2, "num_gpus": 0.0} and not clamped
    gpu_node = {**LARGEST, "GPU": 8.0}
    assert ray_request(Resources(gpus="auto"), gpu_node, gpu_usable=True)[0]["num_gpus"] == 1.0
    assert ray_request(Resources(gpus="auto"), gpu_node, gpu_usable=False)[0]["num_gpus"] == 0.0
    opts, clamped = ray_request(Resources(memory_gb=64, gpus=1), LARGEST, gpu_usable=False)
    assert opts["memory"] == 16 * GiB and opts["num_gpus"] == 0.0 and clamped


def test_parse_resources():
    (stage, res), = parse_resources(("intrinsics:cpus=8,memory_gb=16,gpus=0.5",))
    assert stage == "intrinsics" and res == Resources(cpus=8, memory_gb=16, gpus=0.5)
    assert parse_resources(("frames:cpus=2",))[0][1] == Resources(cpus=2, memory_gb=2)  # the rest: defaults
    for bad, msg in [("decode:cpus=1", "STAGE one of"), ("frames:threads=2", "is not cpus="),
                     ("frames:cpus=-1", "must not be negative"), ("frames", "expected STAGE:")]:
        with pytest.raises(ValueError, match=msg):
            parse_resources((bad,))


def _explode(task: FrameTask) -> dict:
    if task.video_id == "bad":
        raise ZeroDivisionError("a bug in the worker")
    return {"video_id": task.video_id, "status": "ok", "error": None}


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_raising_worker_is_a_status_row(tmp_path, jobs):
    tasks = [FrameTask(vid, tmp_path, tmp_path, tmp_path, None) for vid in ("a", "bad", "c")]
    rows = dict(LocalExecutor(jobs).map(_explode, tasks, "frames"))
    assert [rows[i]["status"] for i in range(3)] == ["ok", "worker_error", "ok"]
    assert rows[1]["error"] == "ZeroDivisionError: a bug in the worker"


def _die_on_bad(task: FrameTask) -> dict:
    import os
    import signal
    import time

    time.sleep(0.3 if task.video_id == "bad" else 1.5)
    if task.video_id == "bad":
        os.kill(os.getpid(), signal.SIGKILL)
    return {"video_id": task.video_id, "status": "ok", "error": None}


def test_only_the_task_whose_worker_died_is_lost(tmp_path):
    """--worker-retries 0: the healthy task that shared the broken pool runs again, it is not lost with it."""
    tasks = [FrameTask(vid, tmp_path, tmp_path, tmp_path, None) for vid in ("a", "bad", "c")]
    rows = dict(LocalExecutor(2, retries=0).map(_die_on_bad, tasks, "frames"))
    assert [rows[i]["status"] for i in range(3)] == ["ok", "worker_lost", "ok"], rows
    assert rows[1]["error"].startswith("worker process died (signal 9)"), rows[1]
    rows = dict(LocalExecutor(2, retries=1).map(_die_on_bad, tasks, "frames"))
    assert [rows[i]["status"] for i in range(3)] == ["ok", "worker_lost", "ok"], rows
    assert "2 times" in rows[1]["error"], rows[1]


def test_killed_pool_worker_is_retried_or_reported(tmp_path, long_videos):
    """--jobs 2: a killed worker process breaks the pool; its unfinished videos are rerun in a fresh one."""
    base = ["all", long_videos, "--trim-s", "1", "--retries", "0"]
    assert curate(*base, "--root", tmp_path / "one").exit_code == 0
    root = tmp_path / "pool"
    video, frames = root / "k" / "videos" / "l1.mp4", root / "k" / "frames" / ".tmp-l1"  # staging
    cmd = [sys.executable, "-m", "kbr.curate", *map(str, base), "--root", str(root), "--jobs", "2"]

    proc = subprocess.Popen([*cmd, "--worker-retries", "0"], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    kill_worker(proc, video, frames, marker="curate")
    assert proc.wait(timeout=300) == 1, proc.stderr.read()[-3000:]
    rows = {r["video_id"]: r for r in tables(root, "k")[0].to_pylist()}
    assert rows["l1"]["status"] == "worker_lost" and "worker process died" in rows["l1"]["error"], rows["l1"]
    assert rows["l2"]["status"] == "ok", rows["l2"]  # it shared the broken pool: run again, not lost

    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    kill_worker(proc, video, frames, marker="curate")
    assert proc.wait(timeout=300) == 0, proc.stderr.read()[-3000:]
    same_index(tmp_path / "one", root, "k")
    assert not list(root.rglob(".tmp-*"))
