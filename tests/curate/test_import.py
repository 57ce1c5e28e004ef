"""``kbr curate import kitti|mannequin``: tiny copies of both official layouts, built here; then the mixture trains."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from kbr.curate.cli import app
from kbr.eval.synth.clips import texture

P02 = (720.0, 721.0, 60.5, 18.25)  # fx, fy, cx, cy of P_rect_02 (P_rect_03: cx + 1)


def _images(folder, names, hw, seed, fmt="PNG"):
    h, w = hw
    tex = texture(w + 4 * len(names) + 8, h + 8, seed=seed)
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        Image.fromarray(np.ascontiguousarray(tex[4:4 + h, 4 * i:4 * i + w])).save(folder / name, fmt, quality=95)


def _calib(path, s_rect_wh):
    fx, fy, cx, cy = P02
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam, dx in (("02", 0.0), ("03", 1.0)):
        lines += [f"S_{cam}: 1.392000e+03 5.120000e+02", f"S_rect_{cam}: {s_rect_wh[0]:e} {s_rect_wh[1]:e}",
                  f"P_rect_{cam}: {fx:e} 0 {cx + dx:e} 44.8 0 {fy:e} {cy:e} 0.2 0 0 1 0.0027"]
    path.write_text("\n".join(lines) + "\n")


def make_kitti(tmp):
    """SRC with two dates (their sizes differ, 2011_09_28's calibration is at twice its stored size) and splits."""
    src, splits = tmp / "kitti_raw", tmp / "kitti_splits"
    drives = {"2011_09_26/2011_09_26_drive_0001_sync": ((38, 124), 10), "2011_09_26/2011_09_26_drive_0002_sync":
              ((38, 124), 10), "2011_09_28/2011_09_28_drive_0001_sync": ((37, 122), 8)}
    for i, (seq, (hw, n)) in enumerate(drives.items()):
        for cam in ("image_02", "image_03"):
            _images(src / seq / cam / "data", [f"{j:010d}.png" for j in range(n)], hw, seed=i)
    _calib(src / "2011_09_26" / "calib_cam_to_cam.txt", (124, 38))
    _calib(src / "2011_09_28" / "calib_cam_to_cam.txt", (244, 74))
    d1, d2, d3 = drives
    splits.mkdir()
    (splits / "train_files.txt").write_text("".join(f"{d1} {j} {s}\n" for j in range(1, 9) for s in "lr")
                                            + "".join(f"{d3} {j} l\n" for j in range(1, 7)))
    (splits / "val_files.txt").write_text("".join(f"{d2} {j} l\n" for j in range(1, 9)))
    (splits / "test_files.txt").write_text(f"{d1} 5 l\n")  # also in train: test wins
    return src, splits


def _mc_calib(path, frames, hw, scale=1):
    h, w = hw[0] * scale, hw[1] * scale
    lines = [f"{len(frames)} {frames[0]}"]
    for _ in frames:
        lines += [f"0 {h - 1} 0 {w - 1}", f"{0.9 * w} {0.9 * w} {w / 2} {h / 2}", "1 0 0", "0 1 0", "0 0 1", "0 0 0"]
    path.write_text("\n".join(lines) + "\n")


def make_mannequin(tmp):
    """SRC/<mode>/<seq>/<frame:05>.jpg + calibration.txt (clip b's at twice its size, frame 8 left out)."""
    src, splits = tmp / "mc", tmp / "mc_splits"
    clips = {("train", "a0"): range(1, 9), ("train", "b1"): range(1, 9), ("val", "c2"): range(1, 7)}
    for i, ((mode, seq), frames) in enumerate(clips.items()):
        _images(src / mode / seq, [f"{j:05d}.jpg" for j in frames], (40, 72), seed=10 + i, fmt="JPEG")
        covered = list(frames)[:-1] if seq == "b1" else list(frames)
        _mc_calib(src / mode / seq / "calibration.txt", covered, (40, 72), scale=2 if seq == "b1" else 1)
    splits.mkdir()
    (splits / "train_files.txt").write_text("".join(f"a0 {j:05d}\n" for j in range(1, 9))
                                            + "".join(f"b1 {j:05d}\n" for j in range(2, 8)))
    (splits / "val_files.txt").write_text("".join(f"c2 {j:05d}\n" for j in range(1, 7)))
    return src, splits


def run(*args):
    return CliRunner().invoke(app, ["import", *map(str, args)])


def tables(root, name):
    idx = root / name / "index"
    return pq.read_table(idx / "videos.parquet").to_pylist(), pq.read_table(idx / "frames.parquet").to_pylist()


def test_kitti_layout(tmp_path):
    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    r = run("kitti", src, "--splits", splits, "--root", root, "--jobs", "2")
    assert r.exit_code == 0, r.output
    assert "1 split lines name a frame again" in r.output
    videos, frames = tables(root, "kitti")
    ids = {v["video_id"] for v in videos}
    assert ids == {"2011_09_26_drive_0001_sync_02", "2011_09_26_drive_0001_sync_03", "2011_09_26_drive_0002_sync_02",
                   "2011_09_28_drive_0001_sync_02"}  # the cameras a split names, one video each
    assert all(v["status"] == "ok" and v["k_source"] == "calibration" and v["category"] == "driving" for v in videos)
    by = {(f["video_id"], f["frame"]): f for f in frames}
    assert len(frames) == 10 + 10 + 10 + 8  # every frame of a listed camera, listed or not
    left = "2011_09_26_drive_0001_sync_02"
    assert [by[(left, j)]["split"] for j in range(10)] == ["gap"] + ["train"] * 4 + ["test"] + ["train"] * 3 + ["gap"]
    assert {by[("2011_09_26_drive_0002_sync_02", j)]["split"] for j in range(1, 9)} == {"val"}
    for f in frames:
        assert (f["height"], f["width"]) == ((37, 122) if f["video_id"].startswith("2011_09_28") else (38, 124))
        assert f["path"].startswith("/") and Image.open(f["path"]).size == (f["width"], f["height"])
        assert f["time_s"] == pytest.approx(f["frame"] / 10)
    fx, fy, cx, cy = P02
    f = by[(left, 3)]
    assert (f["fx"], f["fy"], f["cx"], f["cy"]) == pytest.approx((fx, fy, cx, cy))
    f = by[("2011_09_26_drive_0001_sync_03", 3)]
    assert f["cx"] == pytest.approx(cx + 1)  # P_rect_03 for the right camera
    f = by[("2011_09_28_drive_0001_sync_02", 3)]  # calibrated at 244x74, stored at 122x37
    assert (f["fx"], f["fy"], f["cx"], f["cy"]) == pytest.approx((fx / 2, fy / 2, cx / 2, cy / 2))
    cfg = json.loads((root / "kitti" / "index" / "config.json").read_text())
    assert cfg["kind"] == "kitti" and cfg["transcode"] is None
    from kbr.curate.index import index_problem

    assert index_problem(root, "kitti") is None  # the tables of one build

    from kbr.train.data import DatasetSpec, SupportDataset

    ds = SupportDataset(DatasetSpec(root / "kitti"), "train", test_supports=False)
    test_row = next(i for i in range(len(ds.key)) if ds.cols["split"][i] == "test")
    assert test_row not in set(ds.targets.tolist()) and not ds.usable[test_row]  # neither target nor support
    assert SupportDataset(DatasetSpec(root / "kitti"), "val", fixed_supp=True).targets.size == 8


def test_mannequin_layout(tmp_path):
    src, splits = make_mannequin(tmp_path)
    root = tmp_path / "data"
    r = run("mannequin", src, "--splits", splits, "--root", root)
    assert r.exit_code == 0, r.output
    assert "1 images are not in their clip's calibration.txt" in r.output
    videos, frames = tables(root, "mannequin")
    assert {(v["video_id"], v["seq"], v["subcategory"]) for v in videos} == {("a0", "train/a0", "train"),
                                                                            ("b1", "train/b1", "train"),
                                                                            ("c2", "val/c2", "val")}
    by = {(f["video_id"], f["frame"]): f for f in frames}
    assert len(frames) == 8 + 8 + 6
    assert by[("b1", 1)]["split"] == "gap" and by[("b1", 2)]["split"] == "train" and by[("c2", 3)]["split"] == "val"
    a, b = by[("a0", 4)], by[("b1", 4)]
    assert (a["fx"], a["cx"], a["cy"]) == pytest.approx((0.9 * 72, 36, 20))
    assert (b["fx"], b["cx"], b["cy"]) == pytest.approx((0.9 * 72, 36, 20))  # given at 144x80, scaled to 72x40
    assert by[("b1", 8)]["fx"] is None  # not in its calibration: no K
    assert all((f["width"], f["height"]) == (72, 40) and f["time_s"] is None for f in frames)


def test_transcode(tmp_path):
    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    r = run("kitti", src, "--splits", splits, "--root", root, "--dataset", "kitti_jpg", "--transcode", "jpg")
    assert r.exit_code == 0, r.output
    _, frames = tables(root, "kitti_jpg")
    for f in frames:
        assert f["path"].startswith("kitti_jpg/frames/") and f["path"].endswith(f"{f['frame']:010d}.jpg")
        with Image.open(root / f["path"]) as im:
            assert im.format == "JPEG" and im.size == (f["width"], f["height"])
    again = run("kitti", src, "--splits", splits, "--root", root, "--dataset", "kitti_jpg", "--transcode", "jpg")
    assert again.exit_code == 0 and tables(root, "kitti_jpg")[1] == frames  # the copies are reused


def _one_error(r, *words):
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.output
    for w in words:
        assert str(w) in lines[0], r.output
    assert "Traceback" not in r.output


def test_kitti_bad_input(tmp_path):
    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    _one_error(run("kitti", tmp_path / "nope", "--splits", splits, "--root", root), "SRC", "no such folder")
    _one_error(run("kitti", src, "--splits", tmp_path / "nope", "--root", root), "--splits", "nope")
    _one_error(run("kitti", src, "--splits", src, "--root", root), "no train_files.txt")
    calib = src / "2011_09_28" / "calib_cam_to_cam.txt"
    text = calib.read_text()
    calib.unlink()
    _one_error(run("kitti", src, "--splits", splits, "--root", root), calib, "calibration")
    calib.write_text(text.replace("P_rect_02", "Q_rect_02"))
    _one_error(run("kitti", src, "--splits", splits, "--root", root), calib, "P_rect_02")
    calib.write_text(text)
    missing = src / "2011_09_28/2011_09_28_drive_0001_sync/image_02/data/0000000003.png"
    missing.rename(missing.with_suffix(".bak"))
    _one_error(run("kitti", src, "--splits", splits, "--root", root), "train_files.txt:19", missing, "no such image")
    missing.with_suffix(".bak").rename(missing)
    with open(splits / "val_files.txt", "a") as f:
        f.write("2011_09_26/2011_09_26_drive_0002_sync 4\n")
    _one_error(run("kitti", src, "--splits", splits, "--root", root), "val_files.txt:9", "3 fields")
    (splits / "val_files.txt").write_text("2011_09_26/2011_09_26_drive_0003_sync 0 r\n")
    one = src / "2011_09_26/2011_09_26_drive_0003_sync/image_03/data"
    _images(one, ["0000000000.png"], (38, 124), seed=5)
    _one_error(run("kitti", src, "--splits", splits, "--root", root), one, "1 frame")
    assert not (root / "kitti" / "index").exists()  # nothing was written by any of them


def test_mannequin_bad_input(tmp_path):
    src, splits = make_mannequin(tmp_path)
    root = tmp_path / "data"
    calib = src / "train" / "a0" / "calibration.txt"
    text = calib.read_text()
    calib.unlink()
    _one_error(run("mannequin", src, "--splits", splits, "--root", root), calib, "calibration")
    calib.write_text(text.replace("0 0 0\n", "0 0\n", 1))
    _one_error(run("mannequin", src, "--splits", splits, "--root", root), f"{calib}:7", "3 numbers")
    calib.write_text(text)
    with open(splits / "val_files.txt", "a") as f:
        f.write("c2 00009\n")
    _one_error(run("mannequin", src, "--splits", splits, "--root", root), "val_files.txt:7",
               src / "val" / "c2" / "00009.jpg")
    with open(splits / "val_files.txt", "w") as f:
        f.write("a0 00003\n")  # a val line's clip is read from SRC/val/, which has no a0
    _one_error(run("mannequin", src, "--splits", splits, "--root", root), src / "val" / "a0", "no such folder")
    assert not (root / "mannequin").exists()


def test_mannequin_published_split_as_it_ships(tmp_path):
    """A clip id under train and test (two folders, two clips) and clips of one image: imported, reported, no stop."""
    src, splits = make_mannequin(tmp_path)
    _images(src / "test" / "a0", [f"{j:05d}.jpg" for j in range(1, 5)], (40, 72), seed=20, fmt="JPEG")
    _mc_calib(src / "test" / "a0" / "calibration.txt", list(range(1, 5)), (40, 72))
    for seq in ("s1", "s2"):  # one image each, as 23 clips of the authors' train split
        _images(src / "train" / seq, ["00003.jpg"], (40, 72), seed=21, fmt="JPEG")
        _mc_calib(src / "train" / seq / "calibration.txt", [3], (40, 72))
    with open(splits / "train_files.txt", "a") as f:
        f.write("s1 00003\ns2 00003\n")
    (splits / "test_files.txt").write_text("a0 00002\na0 00003\n")
    root = tmp_path / "data"
    r = run("mannequin", src, "--splits", splits, "--root", root)
    assert r.exit_code == 0, r.output
    assert ("note: clip a0 is listed under train and test (train_files.txt:1, test_files.txt:1): a mode is its own "
            "folder, so it is 2 clips, train/a0 as a0, test/a0 as a0_test") in r.output
    assert ("note: skipped 2 clips holding one image (2 split lines; a target needs a neighbour on each side, the "
            "authors' loader draws another item): train/s1, train/s2") in r.output
    videos, frames = tables(root, "mannequin")
    assert {(v["video_id"], v["seq"]) for v in videos} == {("a0", "train/a0"), ("b1", "train/b1"), ("c2", "val/c2"),
                                                          ("a0_test", "test/a0")}
    by = {(f["video_id"], f["frame"]): f["split"] for f in frames}
    assert by[("a0", 2)] == "train" and by[("a0_test", 2)] == "test" and by[("a0_test", 1)] == "gap"
    assert not any(f["video_id"] in ("s1", "s2") for f in frames)
    cfg = json.loads((root / "mannequin" / "index" / "config.json").read_text())
    assert len(cfg["notes"]) == 2


def test_corrupt_image_is_a_status(tmp_path):
    src, splits = make_kitti(tmp_path)
    bad = src / "2011_09_26/2011_09_26_drive_0001_sync/image_03/data/0000000004.png"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    root = tmp_path / "data"
    r = run("kitti", src, "--splits", splits, "--root", root)
    assert r.exit_code == 1 and str(bad) in r.output, r.output
    videos, frames = tables(root, "kitti")
    row = next(v for v in videos if v["video_id"] == "2011_09_26_drive_0001_sync_03")
    assert row["status"] == "corrupt" and str(bad) in row["error"] and row["n_frames"] == 9
    assert all(f["path"] != str(bad) for f in frames) and len(frames) == 37
    assert all(v["status"] == "ok" for v in videos if v is not row)


def test_corrupt_jpeg_is_a_status(tmp_path):
    src, splits = make_mannequin(tmp_path)
    bad = src / "train" / "a0" / "00004.jpg"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size * 2 // 3])
    r = run("mannequin", src, "--splits", splits, "--root", tmp_path / "data")
    assert r.exit_code == 1 and str(bad) in r.output, r.output
    videos, frames = tables(tmp_path / "data", "mannequin")
    assert [v["video_id"] for v in videos if v["status"] == "corrupt"] == ["a0"] and len(frames) == 21


def test_lock_held(tmp_path):
    from kbr.curate.util import run_lock

    src, splits = make_kitti(tmp_path)
    root = tmp_path / "data"
    with run_lock(root / "kitti"):
        _one_error(run("kitti", src, "--splits", splits, "--root", root), "holds")
    assert not (root / "kitti" / "index").exists()


def test_mixture_trains_and_shows(tmp_path):
    """A `tiny` run and a `kbr` show-batch over SlowTV, KITTI and the Mannequin Challenge together."""
    from kbr.train.cli import app as train_app
    from tests.helpers import make_dataset

    root = tmp_path / "data"
    slowtv = make_dataset(root, "slowtv", size=(64, 48))
    assert run("kitti", *make_kitti(tmp_path)[:1], "--splits", tmp_path / "kitti_splits", "--root", root).exit_code == 0
    src, splits = make_mannequin(tmp_path)
    assert run("mannequin", src, "--splits", splits, "--root", root).exit_code == 0
    data = [a for d in (slowtv, root / "kitti", root / "mannequin") for a in ("--data", str(d))]
    small = ["--set", "model.depth.pretrained=false", "--set", "model.pose.pretrained=false",
             "--set", "model.depth.encoder=resnet10t", "--set", "model.pose.encoder=resnet10t"]
    # n_per_epoch 2 of each of the 3 datasets at batch 2: 3 steps an epoch, so step 3 validates
    r = CliRunner().invoke(train_app, ["fit", "--config", "tiny", *data, "--out", str(tmp_path / "run"),
                                       "--max-steps", "3", "--device", "cpu", "--no-progress", "--set",
                                       "data.workers=0", "--set", "data.batch_size=2", "--set",
                                       "data.n_per_epoch={default: 2}", "--set", "data.val_batches=1"])
    assert r.exit_code == 0, r.output
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert any(rec.get("step") == 3 for rec in log)
    out = tmp_path / "show"
    r = CliRunner().invoke(train_app, ["show-batch", "--config", "kbr", *data, "--out", str(out), "--n", "16",
                                       "--seed", "1", "--set", "data.workers=0", *small])  # seed 1: all three
    assert r.exit_code == 0, r.output
    recs = json.loads((out / "batch.json").read_text())
    assert {rec["dataset"] for rec in recs} == {"slowtv", "kitti", "mannequin"}
    stored = {"slowtv": {(48, 64)}, "kitti": {(38, 124), (37, 122)}, "mannequin": {(40, 72)}}
    for rec in recs:  # each dataset at its stored size; KITTI's supports are +-1
        assert tuple(rec["src_hw"]) in stored[rec["dataset"]]
        assert rec["dataset"] != "kitti" or rec["k"] == 1
