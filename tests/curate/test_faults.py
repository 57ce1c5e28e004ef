"""Faults and careless runs lose nothing (issue 28): forgotten options, killed drivers, damaged sources."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kbr.eval.synth.clips import render_video
from tests.helpers import REPO, curate, tables, write_manifest

CURATED = ["--trim-s", "0", "--keep", "50", "--every", "50", "--split-gap", "5"]  # as `make demo` curates


def _rows(videos, names: dict[str, str]) -> list[dict]:
    return [{"video_id": vid, "path": str(videos[name].path), "category": "natural"} for vid, name in names.items()]


def _images(root: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in sorted(root.rglob("*.jpg"))}


def _same(a, b) -> bool:
    return all(x.equals(y) for x, y in zip(a, b))


# -- 1. a run that does not name the frame options keeps the ones the dataset was curated with ------------------


def test_runs_without_frame_options_keep_the_curated_index(tmp_path, videos):
    manifest = write_manifest(tmp_path / "cur.csv", _rows(videos, {"a": "v25", "b": "v30"}))
    root = tmp_path / "d"
    assert curate("all", manifest, "--root", root, *CURATED).exit_code == 0
    index, images = tables(root, "cur"), _images(root)
    assert index[1].num_rows == 2 * 400
    config = json.loads((root / "cur" / "index" / "config.json").read_text())

    for command in ("download", "index", "shots", "frames", "all"):
        res = curate(command, manifest, "--root", root)
        assert res.exit_code == 0, (command, res.output)
        assert "stale" not in res.output
        assert _same(tables(root, "cur"), index), command
        now = json.loads((root / "cur" / "index" / "config.json").read_text())
        assert {k: now[k] for k in ("keep", "every", "trim_start_s", "split_gap")} == {
            k: config[k] for k in ("keep", "every", "trim_start_s", "split_gap")}, command
    assert _images(root) == images  # not one image rewritten

    # options given on the command line still win: the index says the frames were made with others
    res = curate("index", manifest, "--root", root, "--keep", "10", "--every", "25")
    assert res.exit_code == 1
    vt, ft = tables(root, "cur")
    assert vt.column("status").to_pylist() == ["stale", "stale"] and ft.num_rows == 0
    assert curate("index", manifest, "--root", root).exit_code == 0  # the frames' own options come back
    assert _same(tables(root, "cur"), index)


def test_negative_zero_trim_is_the_curated_zero(tmp_path, videos):
    manifest = write_manifest(tmp_path / "z.csv", _rows(videos, {"a": "v25"}))
    root = tmp_path / "d"
    assert curate("all", manifest, "--root", root, *CURATED).exit_code == 0
    res = curate("all", manifest, "--root", root, *CURATED[2:], "--trim-s", "-0")
    assert res.exit_code == 0, res.output
    assert "curated with other frame options" not in res.output


def test_absurd_grid_rates_are_refused_at_the_option_check(tmp_path, videos):
    manifest = write_manifest(tmp_path / "f.csv", _rows(videos, {"a": "v25"}))
    res = curate("all", manifest, "--root", tmp_path / "d", "--fps", "1e19", "--keep", "1", "--every", "1000000000")
    assert res.exit_code == 2, res.output
    assert [ln for ln in res.output.splitlines() if ln.startswith("error: ")] == [
        "error: --fps 10000000000000000000: must be at most 1000 (frames a second on the sampling grid)"]
    assert not (tmp_path / "d" / "f").exists()


# -- 2. workers die with their driver, and hold the run lock while they live ------------------------------------


def _children(pid: int) -> list[int]:
    out = []
    for p in filter(str.isdigit, os.listdir("/proc")):
        try:
            if f"PPid:\t{pid}\n" in Path(f"/proc/{p}/status").read_text():
                out.append(int(p))
        except OSError:
            continue
    return out


def _running(pid: int) -> bool:
    try:
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()  # a zombie holds no files
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_driver_takes_its_workers_and_keeps_the_lock_until_they_are_gone(tmp_path, sig):
    rows = []
    for i in range(3):
        render_video(tmp_path / f"l{i}.mp4", fps=30, duration_s=60, size=(320, 192), gop=60, seed=7 + i)
        rows.append({"video_id": f"l{i}", "path": str(tmp_path / f"l{i}.mp4"), "category": "natural"})
    manifest = write_manifest(tmp_path / "k.csv", rows)
    root = tmp_path / "d"
    cmd = [sys.executable, "-m", "kbr.curate", "all", str(manifest), "--root", str(root), "--trim-s", "1",
           "--jobs", "2"]
    driver = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while driver.poll() is None and len(list((root / "k" / "frames").glob(".tmp-l*/*/*.jpg"))) < 20 and \
            time.time() < deadline:
        time.sleep(0.01)
    workers = _children(driver.pid)
    assert driver.poll() is None and len(workers) == 2, "the run ended before it could be killed"
    os.kill(driver.pid, sig)
    driver.wait()

    fd = os.open(root / "k" / ".lock", os.O_RDWR)
    try:
        while True:  # the moment the lock is free, no worker of the killed run may be running
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                assert time.time() < deadline, "the lock was never released"
                time.sleep(0.005)
        assert [w for w in workers if _running(w)] == []
    finally:
        os.close(fd)
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "FileExistsError" not in res.stderr and "Traceback" not in res.stderr
    vt, ft = tables(root, "k")
    assert vt.column("status").to_pylist() == ["ok"] * 3 and ft.num_rows == 3 * 280
    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*.jpg")) == sorted(ft.column("path").to_pylist())


# -- 5. a damaged new source never costs the frames of the earlier one ------------------------------------------


def test_a_truncated_new_source_leaves_the_earlier_frames_and_says_so(tmp_path, videos):
    src = tmp_path / "clip.mp4"
    shutil.copyfile(videos["v25"].path, src)
    manifest = write_manifest(tmp_path / "src.csv", [{"video_id": "a", "path": str(src), "category": "natural"}])
    root = tmp_path / "d"
    assert curate("all", manifest, "--root", root, *CURATED).exit_code == 0
    index, images = tables(root, "src"), _images(root)

    data = videos["v25"].path.read_bytes()
    src.write_bytes(data[: len(data) // 2])  # replaced by a truncated copy
    res = curate("all", manifest, "--root", root)
    assert res.exit_code == 1, res.output
    assert _images(root) == images  # every earlier image is still there, untouched
    vt, ft = tables(root, "src")
    assert vt.column("status").to_pylist() == ["corrupt"] and ft.num_rows == 0
    error = vt.column("error").to_pylist()[0]
    assert error.startswith("truncated") and "the 400 frames extracted earlier are kept in frames/a" in error
    assert not list((root / "src" / "frames").glob(".tmp-*"))

    shutil.copyfile(videos["v25"].path, src)  # restored: the earlier frames are the index again, none redone
    res = curate("all", manifest, "--root", root)
    assert res.exit_code == 0, res.output
    vt, ft = tables(root, "src")  # (the videos row counts one more probe of the source: attempts)
    assert ft.equals(index[1]) and vt.column("status").to_pylist() == ["ok"] and _images(root) == images


def test_a_run_killed_between_the_swap_renames_recovers_the_new_frames(tmp_path, videos):
    from kbr.curate.frames import DONE, staging

    src = tmp_path / "clip.mp4"
    shutil.copyfile(videos["v25"].path, src)
    manifest = write_manifest(tmp_path / "sw.csv", [{"video_id": "a", "path": str(src), "category": "natural"}])
    root = tmp_path / "d"
    assert curate("all", manifest, "--root", root, *CURATED).exit_code == 0
    index = tables(root, "sw")
    out = root / "sw" / "frames" / "a"
    os.replace(out, staging(out))  # as if killed after the old folder went and before the new one came
    assert (staging(out) / DONE).is_file() and not out.exists()
    assert curate("all", manifest, "--root", root).exit_code == 0
    assert _same(tables(root, "sw"), index) and not staging(out).exists()
