"""Imports that corrupted in silence: a drive name under two dates, an empty split file, damaged JPEG copies,
NaN in a calibration, a killed worker, a --dataset that names a curated dataset."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from kbr.eval.synth.clips import render_video
from tests.curate.test_import import _calib, _images, _one_error, make_kitti, make_mannequin, run, tables
from tests.helpers import REPO, curate, write_manifest


def test_one_drive_name_under_two_dates_gives_two_videos(tmp_path):
    src, splits = tmp_path / "raw", tmp_path / "sp"
    for i, date in enumerate(("2011_09_26", "2011_09_28")):
        _images(src / date / "drive_x" / "image_02" / "data", [f"{j:010d}.png" for j in range(10)], (38, 124),
                seed=i)
        _calib(src / date / "calib_cam_to_cam.txt", (124, 38))
    splits.mkdir()
    (splits / "train_files.txt").write_text("".join(f"{d}/drive_x {j} l\n" for d in ("2011_09_26", "2011_09_28")
                                                    for j in range(1, 9)))
    root = tmp_path / "data"
    r = run("kitti", src, "--splits", splits, "--root", root, "--transcode", "jpg")
    assert r.exit_code == 0, r.output
    videos, frames = tables(root, "kitti")
    assert len(videos) == 2 and len({v["video_id"] for v in videos}) == 2
    assert len(frames) == 20 and len({f["path"] for f in frames}) == 20
    by_id = {v["video_id"]: v["subcategory"] for v in videos}
    for f in frames:  # each JPEG copy is of its own date's image
        assert by_id[f["video_id"]] in f["path"] or by_id[f["video_id"]] in f["video_id"]


def test_an_empty_split_file_never_replaces_an_index(tmp_path):
    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    assert run("kitti", src, "--splits", splits, "--root", root).exit_code == 0
    before = tables(root, "kitti")
    (splits / "train_files.txt").write_text("")
    (splits / "val_files.txt").unlink()
    (splits / "test_files.txt").unlink()
    _one_error(run("kitti", src, "--splits", splits, "--root", root), "train_files.txt")
    assert tables(root, "kitti") == before


def test_damaged_jpeg_copies_are_made_again_and_verify_checks_imports(tmp_path):
    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    assert run("kitti", src, "--splits", splits, "--root", root, "--transcode", "jpg").exit_code == 0
    _, frames = tables(root, "kitti")
    copy = root / frames[3]["path"]
    good = copy.read_bytes()
    copy.write_bytes(good[: len(good) // 2])
    res = curate("verify", root / "kitti")
    assert res.exit_code == 1 and frames[3]["path"] in res.output and "choose slowtv" not in res.output
    r = run("kitti", src, "--splits", splits, "--root", root, "--transcode", "jpg")
    assert r.exit_code == 0, r.output
    assert copy.read_bytes() == good  # made again from its source
    assert curate("verify", root / "kitti").exit_code == 0


def test_nan_in_a_mannequin_calibration_is_refused(tmp_path):
    src, splits = make_mannequin(tmp_path)
    calib = src / "train" / "a0" / "calibration.txt"
    lines = calib.read_text().splitlines()
    lines[2] = "nan 64.8 36 20"
    calib.write_text("\n".join(lines) + "\n")
    _one_error(run("mannequin", src, "--splits", splits, "--root", tmp_path / "data"), f"{calib}:3")
    lines[2] = "64.8 inf 36 20"
    calib.write_text("\n".join(lines) + "\n")
    _one_error(run("mannequin", src, "--splits", splits, "--root", tmp_path / "data"), f"{calib}:3")


def test_an_import_never_replaces_a_curated_dataset(tmp_path):
    clip = render_video(tmp_path / "c.mp4", fps=25, duration_s=6, gop=50, seed=1).path
    m = write_manifest(tmp_path / "kitti.csv", [{"video_id": "a", "path": str(clip), "category": "natural"}])
    root = tmp_path / "data"
    assert curate("all", m, "--root", root, "--trim-s", "0", "--keep", "10", "--every", "25",
                  "--split-gap", "2").exit_code == 0
    before = (root / "kitti" / "index" / "videos.parquet").read_bytes()
    src, splits = make_kitti(tmp_path)
    _one_error(run("kitti", src, "--splits", splits, "--root", root), "--dataset", "slowtv")
    assert (root / "kitti" / "index" / "videos.parquet").read_bytes() == before
    shutil.rmtree(root / "kitti" / "index")  # (nor over its frames alone)
    _one_error(run("kitti", src, "--splits", splits, "--root", root), "--dataset")
    assert pq.read_table(tmp_path / "data" / "kitti" / "frames" / "a" / "_frames.parquet").num_rows > 0


def test_an_import_whose_workers_are_killed_still_writes_its_index(tmp_path):
    """Each pool worker is SIGKILLed as it starts (its first getppid, in `die_with_parent`): no traceback."""
    if shutil.which("strace") is None:
        pytest.skip("strace is not installed")
    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    cmd = ["strace", "-f", "-qq", "-o", os.devnull, "-e", "trace=getppid", "-e",
           "inject=getppid:signal=SIGKILL:when=1", sys.executable, "-m", "kbr", "curate", "import", "kitti", str(src),
           "--splits", str(splits), "--root", str(root), "--jobs", "2", "--transcode", "jpg"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-3000:]
    assert len(tables(root, "kitti")[1]) == 38


def test_a_manifest_run_never_replaces_an_import(tmp_path):
    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    assert run("kitti", src, "--splits", splits, "--root", root).exit_code == 0
    before = tables(root, "kitti")
    clip = render_video(tmp_path / "c.mp4", fps=25, duration_s=6, gop=50, seed=1).path
    m = write_manifest(tmp_path / "kitti.csv", [{"video_id": "a", "path": str(clip), "category": "natural"}])
    for command in ("all", "index"):
        res = curate(command, m, "--root", root, "--trim-s", "0", "--keep", "10", "--every", "25")
        assert res.exit_code == 2 and "kitti import" in res.output and "choose slowtv" not in res.output, res.output
        assert "Traceback" not in res.output
    assert tables(root, "kitti") == before
