"""End to end: the real yt-dlp downloads rendered clips from a loopback server, then frames and index."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from kbr.eval.synth.clips import read_code, render_video
from tests.helpers import FAST, REPO, curate, tables, url_rows, write_manifest


def expected_frames(duration_s: float, trim: float, keep: int, every: int, trim_end: float | None = None,
                    fps: int = 10) -> list[int]:
    k0, k1 = math.ceil(trim * fps), math.ceil((duration_s - (trim if trim_end is None else trim_end)) * fps)
    return [k for k in range(k0, k1) if (k - k0) % every < keep]


def test_good_and_broken_videos_end_with_status_rows(tmp_path, server, videos):
    manifest = write_manifest(tmp_path / "mix.csv", url_rows(server, {
        "good25": "v25.mp4", "gone": "nope.mp4", "garbage": "garbage.mp4", "good30": "v30.mp4",
        "cut": "truncated/v25.mp4"}))
    res = curate("all", manifest, "--root", tmp_path / "data", *FAST)
    assert res.exit_code == 1, res.output
    vt, ft = tables(tmp_path / "data", "mix")
    status = dict(zip(vt.column("video_id").to_pylist(), vt.column("status").to_pylist()))
    assert status == {"good25": "ok", "gone": "not_found", "garbage": "corrupt", "good30": "ok", "cut": "corrupt"}
    errors = dict(zip(vt.column("video_id").to_pylist(), vt.column("error").to_pylist()))
    assert "404" in errors["gone"] and "truncated" in errors["cut"]

    frames = ft.to_pylist()
    assert {f["video_id"] for f in frames} == {"good25", "good30"}
    for vid, name in (("good25", "v25"), ("good30", "v30")):
        rendered = videos[name]
        mine = [f for f in frames if f["video_id"] == vid]
        assert [f["frame"] for f in mine] == expected_frames(40, 2, 10, 25)
        rate = float(rendered.fps)
        for f in mine:  # each stored image is the source frame displayed at its tick
            img = np.asarray(Image.open(tmp_path / "data" / f["path"]))
            assert read_code(img) == math.floor(f["frame"] / 10 * rate + 1e-9)
            assert f["segment"] == (f["frame"] - 20) // 25 and f["path"].endswith(f"{f['frame']:07d}.jpg")
        splits = [f["split"] for f in mine]
        n = len(mine)  # 150 kept frames: m = 135, train 130, gap 10, val 10
        assert (n, splits.count("train"), splits.count("gap"), splits.count("val")) == (150, 130, 10, 10)
        row = next(r for r in vt.to_pylist() if r["video_id"] == vid)
        assert row["sha256"] and row["bytes"] == rendered.path.stat().st_size and row["vcodec"] == "h264"
        assert row["downloader_version"].startswith("yt-dlp") and row["n_frames"] == 150
        assert (tmp_path / "data" / "mix" / "videos" / f"{vid}.info.json").is_file()
    stats = json.loads((tmp_path / "data" / "mix" / "report" / "stats.json").read_text())
    assert stats["videos"] == {"total": 5, "ok": 2, "failed": {"corrupt": 2, "not_found": 1}}
    assert stats["frames"]["by_category"]["natural"] == {"train": 130, "val": 10, "gap": 10}

    # Next run: permanent failures are not retried, transient ones are, good videos are not fetched.
    server.requests.clear()
    res = curate("all", manifest, "--root", tmp_path / "data", *FAST)
    assert res.exit_code == 1
    assert sorted(set(server.requests)) == ["/garbage.mp4", "/truncated/v25.mp4"]
    vt2, ft2 = tables(tmp_path / "data", "mix")
    attempts = dict(zip(vt2.column("video_id").to_pylist(), vt2.column("attempts").to_pylist()))
    assert attempts == {"good25": 1, "gone": 1, "garbage": 2, "good30": 1, "cut": 2}
    assert ft2.equals(ft)

    server.requests.clear()
    curate("download", manifest, "--root", tmp_path / "data", "--retries", "0", "--retry-failed")
    assert "/nope.mp4" in server.requests


def test_rerun_is_a_no_op(tmp_path, server):
    manifest = write_manifest(tmp_path / "ok.csv", url_rows(server, {"a": "v25.mp4", "b": "v30.mp4"}))
    assert curate("all", manifest, "--root", tmp_path / "d", *FAST).exit_code == 0
    before = tables(tmp_path / "d", "ok")
    images = sorted((tmp_path / "d" / "ok" / "frames").rglob("*.jpg"))
    stamps = [p.stat().st_mtime_ns for p in images]
    server.requests.clear()
    assert curate("all", manifest, "--root", tmp_path / "d", *FAST).exit_code == 0
    assert server.requests == []
    after = tables(tmp_path / "d", "ok")
    assert after[0].equals(before[0]) and after[1].equals(before[1])
    assert [p.stat().st_mtime_ns for p in images] == stamps
    assert not list((tmp_path / "d").rglob(".tmp-*"))


def test_changed_parameters_re_extract_and_index_flags_stale(tmp_path, server):
    manifest = write_manifest(tmp_path / "p.csv", url_rows(server, {"a": "v25.mp4"}))
    assert curate("all", manifest, "--root", tmp_path / "d", *FAST).exit_code == 0
    res = curate("index", manifest, "--root", tmp_path / "d", "--trim-s", "2", "--keep", "5", "--every", "25")
    assert res.exit_code == 1
    vt, ft = tables(tmp_path / "d", "p")
    assert vt.column("status").to_pylist() == ["stale"] and ft.num_rows == 0
    res = curate("frames", manifest, "--root", tmp_path / "d", "--trim-s", "2", "--keep", "5", "--every", "25",
                 "--image-format", "png", "--force")  # without --force: exit 2, nothing deleted (test_safety.py)
    assert res.exit_code == 0
    vt, ft = tables(tmp_path / "d", "p")
    assert ft.column("frame").to_pylist() == expected_frames(40, 2, 5, 25)
    assert len(list((tmp_path / "d" / "p" / "frames").rglob("*.jpg"))) == 0  # old images went with old params
    assert all(p.endswith(".png") for p in ft.column("path").to_pylist())


def test_parallel_jobs_give_the_same_index(tmp_path, server):
    manifest = write_manifest(tmp_path / "j.csv", url_rows(server, {"a": "v25.mp4", "b": "v30.mp4"}))
    assert curate("all", manifest, "--root", tmp_path / "one", *FAST).exit_code == 0
    assert curate("all", manifest, "--root", tmp_path / "two", "--jobs", "2", *FAST).exit_code == 0
    for t1, t2 in zip(tables(tmp_path / "one", "j"), tables(tmp_path / "two", "j")):
        assert t1.equals(t2)


def test_local_path_rows_are_used_in_place(tmp_path, videos):
    src = videos["v25"].path
    manifest = write_manifest(tmp_path / "loc.csv", [
        {"video_id": "here", "path": str(src), "category": "natural", "trim_start_s": "1", "trim_end_s": "30"},
        {"video_id": "missing", "path": "nope.mp4", "category": "natural", "trim_start_s": "", "trim_end_s": ""}])
    res = curate("all", manifest, "--root", tmp_path / "d", "--trim-s", "2", "--keep", "10", "--every", "25")
    assert res.exit_code == 1
    vt, ft = tables(tmp_path / "d", "loc")
    assert vt.column("status").to_pylist() == ["ok", "missing_file"]
    assert ft.column("frame").to_pylist() == expected_frames(40, 1, 10, 25, trim_end=30)  # the row's trims
    assert vt.column("trim_start_s").to_pylist() == [1.0, 2.0]
    assert not (tmp_path / "d" / "loc" / "videos" / "here.mp4").exists()  # never copied


def test_too_short_video(tmp_path, videos):
    manifest = write_manifest(tmp_path / "s.csv", [{"video_id": "a", "path": str(videos["v25"].path),
                                                     "category": "natural"}])
    assert curate("all", manifest, "--root", tmp_path / "d").exit_code == 1  # 40 s < 300 s + 300 s
    vt, _ = tables(tmp_path / "d", "s")
    assert vt.column("status").to_pylist() == ["too_short"]
    assert "; try --trim-s 0" in vt.column("error")[0].as_py()  # issue 31: the way out


def test_bad_manifest_exits_2_before_any_work(tmp_path):
    manifest = write_manifest(tmp_path / "bad.csv", [
        {"video_id": "a", "url": "ftp://x/a.mp4", "category": "natural"},
        {"video_id": "a", "url": "https://e.com/a.mp4", "category": "natural"}])
    res = curate("all", manifest, "--root", tmp_path / "d")
    assert res.exit_code == 2
    assert "bad.csv:2: url scheme 'ftp' is not http or https" in res.output
    assert not (tmp_path / "d").exists()


def _count_images(root: Path) -> int:
    try:
        return len(list(root.rglob("*.jpg")))
    except FileNotFoundError:  # a video's frames were swapped in from staging while we walked
        return 0


def _run_killed(cmd: list[str], root: Path, kill_after_images: int) -> None:
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        if _count_images(root) >= kill_after_images:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"


def test_kill_and_resume_gives_the_uninterrupted_index(tmp_path, server):
    for name in ("resume1", "resume2"):  # not the long clips of tests/curate/conftest.py: those are 480x272
        render_video(server.folder / f"{name}.mp4", fps=30, duration_s=90, size=(320, 192), gop=60, seed=7)
    manifest = write_manifest(tmp_path / "k.csv", url_rows(server, {"l1": "resume1.mp4", "l2": "resume2.mp4",
                                                                    "gone": "nope.mp4"}))
    base = [sys.executable, "-m", "kbr.curate", "all", str(manifest), "--trim-s", "1", "--retries", "0"]
    subprocess.run([*base, "--root", str(tmp_path / "clean")], cwd=REPO, check=False, capture_output=True)
    killed = tmp_path / "killed"
    _run_killed([*base, "--root", str(killed)], killed, kill_after_images=40)
    _run_killed([*base, "--root", str(killed)], killed, kill_after_images=450)
    server.requests.clear()
    done = subprocess.run([*base, "--root", str(killed)], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 1, done.stderr
    assert "/resume1.mp4" not in server.requests and "/resume2.mp4" not in server.requests  # no re-download
    for clean, resumed in zip(tables(tmp_path / "clean", "k"), tables(killed, "k")):
        assert resumed.equals(clean)
    _, ft = tables(killed, "k")
    assert ft.num_rows == 2 * 400
    for rel in ft.column("path").to_pylist():
        assert (killed / rel).read_bytes() == (tmp_path / "clean" / rel).read_bytes()
    assert sorted(p.relative_to(killed) for p in killed.rglob("*.jpg")) == sorted(
        Path(p) for p in ft.column("path").to_pylist())
    assert not list(killed.rglob(".tmp-*"))
