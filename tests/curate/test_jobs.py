"""``--jobs`` is capped at the videos and the usable CPUs, and the run says so (``--jobs 100000`` once forked that
many workers and loaded the machine for minutes)."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from kbr.curate.executor import LocalExecutor
from kbr.curate.frames import FrameTask
from kbr.curate.util import usable_cpus
from kbr.eval.synth.clips import render_clip, render_video
from tests.helpers import curate, write_manifest


def _siblings(task: FrameTask) -> dict:
    """How many processes share this worker's parent (the pool's workers, the driver's other children)."""
    parent, n = os.getppid(), 0
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            n += Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1] == str(parent)
        except (OSError, IndexError):
            continue
    return {"video_id": task.video_id, "status": "ok", "error": None, "n": n}


def test_a_pool_never_has_more_workers_than_cpus_or_videos():
    tasks = [_task(v) for v in ("a", "b", "c")]
    results = dict(LocalExecutor(8).map(_siblings, tasks, "frames"))
    assert len(results) == 3
    assert max(r["n"] for r in results.values()) <= min(3, usable_cpus()), results


def _task(vid: str):
    from dataclasses import fields

    return FrameTask(**{f.name: (vid if f.name == "video_id" else None) for f in fields(FrameTask)})


def test_a_large_jobs_is_capped_and_said(tmp_path):
    clip = render_video(tmp_path / "c.mp4", fps=25, duration_s=6, gop=50, seed=1).path
    m = write_manifest(tmp_path / "m.csv", [{"video_id": v, "path": str(clip), "category": "natural"}
                                            for v in ("a", "b", "c")])
    res = curate("all", m, "--root", tmp_path / "data", "--trim-s", "0", "--keep", "10", "--every", "25",
                 "--split-gap", "2", "--jobs", "8")
    assert res.exit_code == 0, res.output
    n = min(3, usable_cpus())
    assert f"--jobs 8: {n} worker process" in res.output and f"{usable_cpus()} CPUs here" in res.output


def test_frame_threads_only_where_the_jpeg_threads_leave_cores(tmp_path):
    """FFmpeg's frame threads cost more than they give where the JPEG threads already use the cores
    (bench/extract.py, 2 cores); they are for a task with cores to spare. The images are the same either way."""
    from kbr.curate.frames import FrameParams, extract_video, frame_threads

    base = _task("v")
    assert not frame_threads(replace(base, threads=3, encode_threads=2))
    assert frame_threads(replace(base, threads=4, encode_threads=2))
    assert frame_threads(replace(base, threads=3, encode_threads=1))
    assert LocalExecutor(jobs=1).threads("frames") == usable_cpus()
    clip = render_clip(tmp_path / "c.mp4", fps=30, duration_s=8, gop=60, seed=3, bframes=2, size=(320, 180)).path
    params = FrameParams(trim_start_s="0.5", trim_end_s="0.5", keep=20, every=30)
    images = {}
    for threads in (1, 64):
        out = tmp_path / f"t{threads}" / "v"
        res = extract_video(FrameTask("v", clip, tmp_path, out, params, threads=threads))
        assert res["status"] == "ok" and res["n_frames"] > 20, res
        images[threads] = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*.jpg"))}
    assert images[1] == images[64]
