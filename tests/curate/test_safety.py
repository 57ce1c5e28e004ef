"""Data safety: no silent deletion on changed options, verification on reuse, one run per dataset, durable commits."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from kbr.eval.synth.clips import Shot, read_code, render_tour, render_video
from tests.helpers import REPO, curate, tables, url_rows, write_manifest

QUICK = ["--keep", "10", "--every", "25", "--split-gap", "5"]
FAST = ["--trim-s", "2", *QUICK]


def _rows(videos, names: dict[str, str], **extra) -> list[dict]:
    return [{"video_id": vid, "path": str(videos[name].path), "category": "natural", **extra}
            for vid, name in names.items()]


def _expected(duration_s: float, trim: float, keep: int, every: int, fps: int = 10) -> list[int]:
    k0, k1 = math.ceil(trim * fps), math.ceil((duration_s - trim) * fps)
    return [k for k in range(k0, k1) if (k - k0) % every < keep]


def _images(root: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in sorted(root.rglob("*.jpg")) + sorted(root.rglob("*.png"))}


def _errors(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("error: ")]


# -- 1. a changed option never wipes curated frames unasked --------------------------------------------------


def test_changed_options_exit_2_naming_each_and_delete_nothing(tmp_path, videos):
    manifest = write_manifest(tmp_path / "opt.csv", _rows(videos, {"a": "v25", "b": "v30"}))
    root = tmp_path / "d"
    assert curate("all", manifest, "--root", root, *FAST).exit_code == 0
    before, index = _images(root), tables(root, "opt")

    res = curate("all", manifest, "--root", root, "--trim-s", "2", "--keep", "5", "--every", "25",
                 "--split-gap", "5")
    assert res.exit_code == 2, res.output
    errors = _errors(res.output)
    assert "error: --keep: 10 curated, 5 asked" in errors
    assert errors[0].startswith(f"error: 2 videos under {root / 'opt'} were curated with other frame options")
    assert "--force" in errors[-1] and "another --root" in errors[-1] and len(errors) == 3
    assert "Traceback" not in res.output

    res = curate("frames", manifest, "--root", root, *QUICK, "--trim-s", "300", "--image-format", "png")
    assert res.exit_code == 2
    assert {"error: --trim-s: 2 curated, 300 asked", "error: --image-format: jpg curated, png asked"} <= set(
        _errors(res.output))

    assert _images(root) == before  # not one image rewritten or deleted
    after = tables(root, "opt")
    assert after[0].equals(index[0]) and after[1].equals(index[1])

    # a row's own trims are the manifest's, not an option: named as such
    write_manifest(manifest, _rows(videos, {"a": "v25", "b": "v30"}, trim_start_s="3", trim_end_s=""))
    res = curate("all", manifest, "--root", root, *FAST)
    assert res.exit_code == 2
    assert "error: the manifest's trim_start_s column: 2 curated, 3 asked" in _errors(res.output)
    assert _images(root) == before

    # --force: the user asked, so the affected videos are re-extracted with the new options
    write_manifest(manifest, _rows(videos, {"a": "v25", "b": "v30"}))
    res = curate("all", manifest, "--root", root, "--trim-s", "2", "--keep", "5", "--every", "25",
                 "--split-gap", "5", "--force")
    assert res.exit_code == 0, res.output
    _, ft = tables(root, "opt")
    for vid in ("a", "b"):
        assert [f["frame"] for f in ft.to_pylist() if f["video_id"] == vid] == _expected(40, 2, 5, 25)
    assert sorted(p.relative_to(root).as_posix() for p in _images(root)) == sorted(ft.column("path").to_pylist())


def test_a_new_source_file_is_re_extracted_without_force(tmp_path, videos):
    src = tmp_path / "clip.mp4"
    shutil.copyfile(videos["v25"].path, src)
    manifest = write_manifest(tmp_path / "src.csv", [{"video_id": "a", "path": str(src), "category": "natural"}])
    root = tmp_path / "d"
    assert curate("all", manifest, "--root", root, *FAST).exit_code == 0
    shutil.copyfile(videos["v30"].path, src)  # the user replaced the file: data, not an option
    res = curate("all", manifest, "--root", root, *FAST)
    assert res.exit_code == 0, res.output
    _, ft = tables(root, "src")
    for f in ft.to_pylist():  # every image now comes from the 30 FPS file
        assert read_code(np.asarray(Image.open(root / f["path"]))) == math.floor(f["frame"] / 10 * 30 + 1e-9)



def test_cribstv_changed_shot_options_exit_2_and_delete_nothing(tmp_path):
    tour, _ = render_tour(tmp_path / "tour.mp4", [Shot("pan", 60)] * 3, fps=30, seed=5)
    manifest = write_manifest(tmp_path / "cribstv_opt.csv", [{"video_id": "t", "path": str(tour.path),
                                                             "category": "indoor"}])
    root, frames = tmp_path / "d", tmp_path / "d" / "cribstv_opt" / "frames"
    assert curate("all", manifest, "--root", root).exit_code == 0
    before, index = _images(frames), tables(root, "cribstv_opt")
    shots = root / "cribstv_opt" / "scenes" / "t.json"
    shots_before = shots.read_bytes()
    assert before

    for args, line in ((["--threshold", "5"], "error: --threshold: unset curated, 5 asked"),
                       (["--shot-margin-s", "0.2"], "error: --shot-margin-s: 0.1 curated, 0.2 asked")):
        res = curate("all", manifest, "--root", root, *args)
        assert res.exit_code == 2, res.output
        errors = _errors(res.output)
        assert errors[0].startswith(f"error: 1 video under {root / 'cribstv_opt'} was curated with other frame")
        assert line in errors and "--force" in errors[-1] and len(errors) == 3
        assert "Traceback" not in res.output
        assert shots.read_bytes() == shots_before  # refused before the shots stage too

    # `frames` alone with other shot options (its shots would need detecting again) stops the same way, before
    # the index loses the video
    res = curate("frames", manifest, "--root", root, "--threshold", "5")
    assert res.exit_code == 2, res.output
    errors = _errors(res.output)
    assert "error: --threshold: unset curated, 5 asked" in errors and "`kbr curate all`" in errors[-1]
    assert "Traceback" not in res.output
    now = tables(root, "cribstv_opt")
    assert now[0].equals(index[0]) and now[1].equals(index[1])

    # the way the not_detected hint leads: shots again with the new threshold, then frames with it
    assert curate("shots", manifest, "--root", root, "--threshold", "5").exit_code in (0, 1)
    res = curate("frames", manifest, "--root", root, "--threshold", "5")
    assert res.exit_code == 2 and "error: --threshold: unset curated, 5 asked" in _errors(res.output)

    assert _images(frames) == before  # not one curated image rewritten or deleted
    assert curate("all", manifest, "--root", root).exit_code == 0  # the curated options reuse every image
    assert _images(frames) == before
    after = tables(root, "cribstv_opt")
    assert after[0].equals(index[0]) and after[1].equals(index[1])

# -- 2. reuse checks what it trusts ----------------------------------------------------------------------------


def test_damaged_videos_alone_are_redone_and_counted(tmp_path, videos):
    names = {"gone": "v25", "empty_img": "v30", "empty_part": "v25", "torn_part": "v30", "no_done": "v25",
             "fine": "v30"}
    manifest = write_manifest(tmp_path / "rep.csv", _rows(videos, names))
    root = tmp_path / "d"
    assert curate("all", manifest, "--root", root, *FAST).exit_code == 0
    vt0, ft0 = tables(root, "rep")
    frames = root / "rep" / "frames"
    fine = _images(frames / "fine")
    paths = {vid: [f["path"] for f in ft0.to_pylist() if f["video_id"] == vid] for vid in names}

    for rel in paths["gone"][3:6]:
        (root / rel).unlink()
    (root / paths["empty_img"][-1]).write_bytes(b"")
    (frames / "empty_part" / "_frames.parquet").write_bytes(b"")
    part = frames / "torn_part" / "_frames.parquet"
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    (frames / "no_done" / "_done.json").unlink()

    # the index alone never raises on a damaged video, and never calls it ok
    res = curate("index", manifest, "--root", root, *FAST)
    assert res.exit_code == 1, res.output
    vt, ft = tables(root, "rep")
    status = dict(zip(vt.column("video_id").to_pylist(), vt.column("status").to_pylist()))
    assert status == {**dict.fromkeys(names, "not_extracted"), "fine": "ok"}
    errors = dict(zip(vt.column("video_id").to_pylist(), vt.column("error").to_pylist()))
    assert "3 of 150 images missing or empty" in errors["gone"]
    assert "1 of 150 images missing or empty" in errors["empty_img"]
    assert "_frames.parquet is unreadable" in errors["empty_part"] and "kbr curate frames" in errors["empty_part"]
    assert set(ft.column("video_id").to_pylist()) == {"fine"}

    res = curate("all", manifest, "--root", root, *FAST)
    assert res.exit_code == 0, res.output
    out = " ".join(res.output.split())
    assert "repaired 5 videos" in out
    assert "gone: 3 of 150 images missing or empty" in out and "no_done: _done.json is missing" in out
    vt, ft = tables(root, "rep")
    assert ft.equals(ft0) and vt.column("status").to_pylist() == ["ok"] * len(names)
    assert all((root / rel).stat().st_size > 0 for rel in ft.column("path").to_pylist())
    assert _images(frames / "fine") == fine  # the sound video was not touched
    s = json.loads((root / "rep" / "report" / "stats.json").read_text())
    assert s["repaired"] == 5 and {r["video_id"] for r in s["repairs"]} == set(names) - {"fine"}

    res = curate("all", manifest, "--root", root, *FAST)  # nothing left to repair
    assert res.exit_code == 0 and "repaired" not in res.output
    assert json.loads((root / "rep" / "report" / "stats.json").read_text())["repaired"] == 0


# -- 3. one run per dataset root at a time ---------------------------------------------------------------------

HOLD = """import sys
from pathlib import Path
from kbr.curate.util import run_lock
with run_lock(Path(sys.argv[1])):
    print("held", flush=True)
    sys.stdin.read()
"""


def _holder(data_dir: Path) -> subprocess.Popen:
    """Another process holding the dataset's lock (the real `run_lock`) until its stdin closes."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(data_dir)], cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.fixture()
def long_clip(tmp_path):
    render_video(tmp_path / "long.mp4", fps=30, duration_s=90, size=(320, 192), gop=60, seed=7)
    return write_manifest(tmp_path / "k.csv", [{"video_id": "l1", "path": str(tmp_path / "long.mp4"),
                                                "category": "natural"}])


def test_a_second_run_exits_2_while_another_runs(tmp_path, long_clip):
    root = tmp_path / "d"
    cmd = [sys.executable, "-m", "kbr.curate", "all", str(long_clip), "--root", str(root), "--trim-s", "1"]
    first = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while first.poll() is None and not list(root.rglob("*.jpg")):
        time.sleep(0.01)
    assert first.poll() is None, "the first run ended before the second one started"
    res = curate("all", long_clip, "--root", root, "--trim-s", "1")
    assert res.exit_code == 2
    msg = _errors(res.output)
    assert len(msg) == 1 and msg[0].startswith(f"error: another kbr curate run (pid {first.pid}, started ")
    assert f"holds {root / 'k'}" in msg[0] and "--wait" in msg[0]
    assert first.wait() == 0
    assert curate("all", long_clip, "--root", root, "--trim-s", "1").exit_code == 0
    _, ft = tables(root, "k")
    assert ft.num_rows == 400 and all((root / p).stat().st_size for p in ft.column("path").to_pylist())


def test_wait_waits_and_the_lock_dies_with_its_holder(tmp_path, videos):
    manifest = write_manifest(tmp_path / "w.csv", _rows(videos, {"a": "v25"}))
    root = tmp_path / "d"
    holder = _holder(root / "w")
    try:
        res = curate("all", manifest, "--root", root, *FAST)
        assert res.exit_code == 2
        assert _errors(res.output)[0].startswith(f"error: another kbr curate run (pid {holder.pid}, started ")
        assert not (root / "w" / "videos").exists()  # refused before any work

        waiting = subprocess.Popen([sys.executable, "-m", "kbr.curate", "all", str(manifest), "--root", str(root),
                                    *FAST, "--wait"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                   text=True, env={**os.environ, "COLUMNS": "400"})
        seen = ""
        while f"waiting for another kbr curate run (pid {holder.pid}" not in " ".join(seen.split()):
            line = waiting.stderr.readline()
            assert line, f"the --wait run ended without waiting: {seen}"
            seen += line
        assert waiting.poll() is None and not (root / "w" / "videos").exists()
        holder.send_signal(signal.SIGKILL)  # the OS releases the lock of a killed holder
        holder.wait()
        rest = waiting.stderr.read()
        assert waiting.wait() == 0, seen + rest
    finally:
        if holder.poll() is None:
            holder.kill()
    vt, _ = tables(root, "w")
    assert vt.column("status").to_pylist() == ["ok"]
    assert json.loads((root / "w" / ".lock").read_text())["pid"] == waiting.pid


def test_sweep_leaves_the_temp_files_of_live_processes(tmp_path):
    from kbr.curate.util import sweep_tmp

    live = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        folder = tmp_path / "videos"
        folder.mkdir()
        mine = [folder / f".tmp-{dead.pid}-a.mp4.part", folder / f".tmp-{os.getpid()}-b.json"]
        theirs = folder / f".tmp-{live.pid}-c.json"
        for p in (*mine, theirs):
            p.write_text("x")
        assert sweep_tmp(folder) == 2
        assert [p.exists() for p in mine] == [False, False] and theirs.exists()
    finally:
        live.kill()
        live.wait()


# -- 4. durable commits --------------------------------------------------------------------------------------


@pytest.fixture()
def disk_log(monkeypatch):
    """Every os.fsync (the path it synced) and os.replace, in order; both still do their real work."""
    log: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        log.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst, **kw):
        log.append(("replace", str(dst)))
        return real_replace(src, dst, **kw)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return log


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to name a descriptor")
def test_commits_sync_the_file_then_rename_then_sync_the_folder(tmp_path, disk_log):
    from kbr.curate.frames import PART as FRAME_PART_NAME
    from kbr.curate.index import FRAME_PART, write_table
    from kbr.curate.util import atomic_write_json, commit, tmp_name

    def assert_durable(path: Path) -> None:
        (f, tmp), (r, dst), (d, folder) = disk_log
        assert (f, r, d) == ("fsync", "replace", "fsync")
        assert Path(tmp).parent == path.parent and Path(tmp).name.startswith(".tmp-")  # the file, before
        assert dst == str(path) and folder == str(path.parent)  # the rename, then its folder
        disk_log.clear()

    atomic_write_json(tmp_path / "rec" / "_done.json", {"status": "ok"})
    assert_durable(tmp_path / "rec" / "_done.json")
    assert json.loads((tmp_path / "rec" / "_done.json").read_text()) == {"status": "ok"}

    write_table(FRAME_PART.empty_table(), tmp_path / "index" / "frames.parquet")
    assert_durable(tmp_path / "index" / "frames.parquet")
    assert pq.read_table(tmp_path / "index" / "frames.parquet").schema.names == FRAME_PART.names
    assert isinstance(pq.read_table(tmp_path / "index" / "frames.parquet"), pa.Table)

    # `commit`, which the frames stage uses for a finished _frames.parquet written by pyarrow itself
    part = tmp_path / "frames" / "a" / FRAME_PART_NAME
    part.parent.mkdir(parents=True)
    pq.write_table(FRAME_PART.empty_table(), tmp_name(part))
    disk_log.clear()
    commit(tmp_name(part), part)
    assert_durable(part)
    assert pq.read_table(part).schema.names == FRAME_PART.names and not list(part.parent.glob(".tmp-*"))


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to name a descriptor")
def test_a_downloaded_video_is_synced_before_its_record_is_committed(tmp_path, server, disk_log):
    manifest = write_manifest(tmp_path / "dl.csv", url_rows(server, {"a": "v25.mp4"}))
    res = curate("download", manifest, "--root", tmp_path / "d", "--retries", "0")
    assert res.exit_code == 0, res.output
    videos = tmp_path / "d" / "dl" / "videos"
    video, record = videos / "a.mp4", videos / "a.json"
    assert video.stat().st_size == server.folder.joinpath("v25.mp4").stat().st_size
    i = disk_log.index(("replace", str(video)))
    (f, synced), (d, folder) = disk_log[i - 1], disk_log[i + 1]
    assert (f, d) == ("fsync", "fsync") and folder == str(videos)
    assert Path(synced) == videos / ".tmp-a" / video.name  # the finished download, in its work folder
    assert i < disk_log.index(("replace", str(record)))  # then its record says it is there


def test_stats_json_is_written_while_the_run_lock_is_held(tmp_path, videos, monkeypatch):
    from kbr.curate import report
    from kbr.curate.util import LockHeld, run_lock

    data_dir = tmp_path / "d" / "st"
    held: list[bool] = []
    real = report.atomic_write_json

    def write(path, obj):
        try:
            with run_lock(data_dir):  # a second taker, as another run would be
                held.append(False)
        except LockHeld:
            held.append(True)
        return real(path, obj)

    monkeypatch.setattr(report, "atomic_write_json", write)
    res = curate("all", write_manifest(tmp_path / "st.csv", _rows(videos, {"a": "v25"})), "--root", tmp_path / "d",
                 *FAST)
    assert res.exit_code == 0, res.output
    assert held == [True]
    assert json.loads((data_dir / "report" / "stats.json").read_text())["videos"]["ok"] == 1
