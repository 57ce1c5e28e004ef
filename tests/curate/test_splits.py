"""The authors' split files (issue 29): export from a real curated index, and check a rebuild against a published
split. The published lists here are made by the authors' rule, written out independently below: the trimmed
video's 10-FPS frames numbered from 1, `keep` of every `every` kept, then 90 % minus `gap` to train and the frames
from 90 % plus `gap` on to val."""

from __future__ import annotations

import csv
import json
import re
import shutil

import pytest

from kbr.eval.synth.clips import Shot, render_tour, render_video
from tests.helpers import REPO, curate, write_manifest

OPTS = ["--trim-s", "2", "--keep", "10", "--every", "25", "--split-gap", "5"]  # no --retries: index takes these
VIDEOS = {"clip_a": ("00003", "natural", 40.0), "clip_b": ("00001", "driving", 37.0)}


def authors_lists(seq: str, n_grid: int, keep: int = 10, every: int = 25, gap: int = 5) -> tuple[list, list]:
    """The lines the authors' export writes for a video whose trimmed window holds `n_grid` 10-FPS frames."""
    stems = [s for s in range(1, n_grid + 1) if (s - 1) % every < keep]
    n = int(len(stems) * 0.9)
    return [f"{seq} {s:010d}" for s in stems[:n - gap]], [f"{seq} {s:010d}" for s in stems[n + gap:]]


def write_published(folder, per_seq: dict[str, tuple[list, list]], train: bool = True):
    """``folder/all/{train,val}_files.txt`` with the videos in the given order (the authors' are not sorted)."""
    (folder / "all").mkdir(parents=True, exist_ok=True)
    for i, mode in enumerate(("train", "val")):
        if mode == "val" or train:
            text = "".join(ln + "\n" for lists in per_seq.values() for ln in lists[i])
            (folder / "all" / f"{mode}_files.txt").write_text(text)
    return folder


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Two rendered videos (40 s and 37 s) curated by the real pipeline with 2 s trims: windows of 36 s and 33 s."""
    tmp = tmp_path_factory.mktemp("splits")
    rows = []
    for i, (vid, (seq, cat, dur)) in enumerate(VIDEOS.items()):
        clip = render_video(tmp / f"{vid}.mp4", fps=25, duration_s=dur, gop=50, seed=i + 1)
        rows.append({"video_id": vid, "path": str(clip.path), "category": cat, "subcategory": "", "seq": seq})
    manifest = write_manifest(tmp / "stv.csv", rows)
    res = curate("all", manifest, "--root", tmp / "d", *OPTS)
    assert res.exit_code == 0, res.output
    return tmp, tmp / "d" / "stv", rows


def test_export_writes_the_authors_lines(built, tmp_path):
    _, data, _ = built
    res = curate("export-splits", data, "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    a_train, a_val = authors_lists("00003", 360)
    b_train, b_val = authors_lists("00001", 330)
    out = tmp_path / "out"
    assert (out / "all" / "train_files.txt").read_text().splitlines() == b_train + a_train  # ascending seq
    assert (out / "all" / "val_files.txt").read_text().splitlines() == b_val + a_val
    assert (out / "natural" / "val_files.txt").read_text().splitlines() == a_val
    assert (out / "driving" / "train_files.txt").read_text().splitlines() == b_train
    assert sorted(p.parent.name for p in out.glob("*/*_files.txt")) == ["all"] * 2 + ["driving"] * 2 + ["natural"] * 2
    assert f"{out / 'all' / 'train_files.txt'}: {len(a_train) + len(b_train)} lines" in res.output
    # a second export into the same folder is refused without --force (a published split is never overwritten)
    again = curate("export-splits", data, "--out", out)
    assert again.exit_code == 2 and "already exists: pass --force" in again.output
    assert curate("export-splits", data, "--out", out, "--force").exit_code == 0


def test_check_identical_in_the_authors_order(built, tmp_path):
    _, data, _ = built
    order = {"00003": authors_lists("00003", 360), "00001": authors_lists("00001", 330)}  # not ascending
    pub = write_published(tmp_path / "pub", order)
    res = curate("check-splits", data, pub, "--out", tmp_path / "report.json")
    assert res.exit_code == 0, res.output
    assert "2 identical, 0 differ, 0 missing, 0 not published (compared: train, val)" in res.output
    assert ("note: curated with options other than the authors', so the paper's split cannot match: --trim-start-s "
            "2.0 (the authors': 300.0), --trim-end-s 2.0 (the authors': 300.0), --keep 10 (the authors': 100), "
            "--every 25 (the authors': 250), --split-gap 5 (the authors': 100)") in res.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert [(v["seq"], v["video_id"], v["status"]) for v in report["videos"]] == [
        ("00001", "clip_b", "identical"), ("00003", "clip_a", "identical")]
    assert report["videos"][0]["val"] == {"ours": 9, "published": 9}


def test_check_tells_a_video_that_changed_upstream(built, tmp_path):
    """The paper's clip_b was 3 s longer than ours, and it published a seq we did not curate."""
    _, data, _ = built
    pub = write_published(tmp_path / "pub", {"00003": authors_lists("00003", 360), "00001": authors_lists("00001", 360),
                                             "00005": authors_lists("00005", 100)})
    res = curate("check-splits", data, pub, "--out", tmp_path / "report.json")
    assert res.exit_code == 1, res.output
    by_seq = {v["seq"]: v for v in json.loads((tmp_path / "report.json").read_text())["videos"]}
    b = by_seq["00001"]
    assert b["status"] == "differs" and b["video_id"] == "clip_b"
    assert b["train"] == {"ours": 116, "published": 130} and b["val"] == {"ours": 9, "published": 10}
    # our train list ends where the published one goes on (with the frames of the 3 s we lack, shifted)
    assert b["first_diff"] == {"split": "train", "index": 116, "ours": None,
                               "published": int(authors_lists("00001", 360)[0][116].split()[1])}
    assert (b["ours_s"], b["published_s"], b["trimmed_s"]) == (33.0, 36.0, 33.0)
    assert by_seq["00003"]["status"] == "identical"
    assert by_seq["00005"]["status"] == "missing" and by_seq["00005"]["video_id"] is None
    assert "00001 clip_b: differs (train 116 ours / 130 published, val 9 ours / 10 published)" in res.output
    assert "last kept frame at 33.0 s ours, 36.0 s published" in res.output
    assert "1 identical, 1 differ, 1 missing, 0 not published" in res.output


def test_check_with_the_val_lists_only(built, tmp_path):
    """The authors' large train lists may be absent: the val lists are compared alone."""
    _, data, _ = built
    pub = write_published(tmp_path / "pub", {"00001": authors_lists("00001", 330)}, train=False)
    res = curate("check-splits", data, pub / "all", "--out", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["compared"] == ["val"]
    assert {v["seq"]: v["status"] for v in report["videos"]} == {"00001": "identical", "00003": "not_published"}


def test_bad_published_files_are_refused(built, tmp_path):
    _, data, _ = built
    pub = write_published(tmp_path / "pub", {"00001": authors_lists("00001", 330)})
    val = pub / "all" / "val_files.txt"
    lines = val.read_text().splitlines()
    val.write_text("\n".join(lines[:2] + ["00001 12345"] + lines[2:]) + "\n")
    res = curate("check-splits", data, pub)
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        f"error: {val}:3: expected '<seq> <stem>' (5 and 10 digits), got '00001 12345'"]
    val.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:ab\nsize 9\n")
    res = curate("check-splits", data, pub)
    assert res.exit_code == 2 and "a Git LFS pointer, not the list" in res.output
    empty = tmp_path / "empty"
    empty.mkdir()
    res = curate("check-splits", data, empty)
    assert res.exit_code == 2 and "no train_files.txt or val_files.txt here" in res.output
    res = curate("check-splits", tmp_path / "nothing", pub)
    assert res.exit_code == 2 and "no index here" in res.output


def test_a_row_without_seq_is_named(built, tmp_path):
    tmp, data, rows = built
    root = tmp_path / "d"
    shutil.copytree(data, root / "stv")
    manifest = write_manifest(tmp_path / "stv.csv", [{**rows[0], "seq": ""}, rows[1]])
    assert curate("index", manifest, "--root", root, *OPTS).exit_code == 0
    res = curate("export-splits", root / "stv", "--out", tmp_path / "out")
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        f"error: {root / 'stv' / 'index' / 'videos.parquet'}: video 'clip_a' has no seq: give its row the authors' "
        "5-digit sequence number in the manifest's seq column, then run `kbr curate index`"]
    assert not (tmp_path / "out").exists()
    # check-splits compares the videos with a seq and names the others
    pub = write_published(tmp_path / "pub", {"00001": authors_lists("00001", 330)})
    res = curate("check-splits", root / "stv", pub)
    assert res.exit_code == 0 and "not compared, no seq: clip_a" in res.output
    # a seq used twice is refused by both commands
    write_manifest(tmp_path / "stv.csv", [{**rows[0], "seq": "00001"}, rows[1]])
    assert curate("index", manifest, "--root", root, *OPTS).exit_code == 0
    export = curate("export-splits", root / "stv", "--out", tmp_path / "out")
    for res in (export, curate("check-splits", root / "stv", pub)):
        assert res.exit_code == 2 and "video 'clip_b': seq 00001 is taken by video 'clip_a'" in res.output


def test_slowtv_manifest_carries_the_authors_seqs():
    """Row i is the authors' video i (their urls.txt order): 0-27 natural, 28-30 underwater, 31-39 driving."""
    with open(REPO / "manifests" / "slowtv.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["seq"] for r in rows] == [f"{i:05d}" for i in range(40)]
    assert [r["category"] for r in rows] == ["natural"] * 28 + ["underwater"] * 3 + ["driving"] * 9
    assert [r["subcategory"] for r in rows[17:28]] == ["rain"] + ["snow"] * 5 + ["beach"] + ["tropical"] * 4


def test_cribstv_lines_and_check(tmp_path):
    """CribsTV: '<seq> <scene> <stem>' lines of the kept shots, in order; a rebuild checked against them."""
    clip, _ = render_tour(tmp_path / "tour.mp4", [Shot("pan", 60), Shot("pan", 45), Shot("pan", 50)], fps=30, seed=11)
    manifest = write_manifest(tmp_path / "cribstv_t.csv", [
        {"video_id": "tour", "path": str(clip.path), "category": "indoor", "subcategory": "house", "seq": "00007"}])
    assert curate("all", manifest, "--root", tmp_path / "d").exit_code == 0
    data = tmp_path / "d" / "cribstv_t"
    res = curate("export-splits", data, "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    train = (tmp_path / "out" / "train_files.txt").read_text().splitlines()
    val = (tmp_path / "out" / "val_files.txt").read_text().splitlines()
    assert train and all(re.fullmatch(r"00007 \d{10} \d{10}", ln) for ln in train + val)
    keys = [tuple(int(x) for x in ln.split()[1:]) for ln in train + val]
    assert keys == sorted(keys)
    assert {k[0] for k in keys} <= {0, 1, 2} and min(k[1] for k in keys) >= 1
    assert curate("check-splits", data, tmp_path / "out").exit_code == 0
    (tmp_path / "out" / "train_files.txt").write_text("".join(ln + "\n" for ln in train[:-1]))
    res = curate("check-splits", data, tmp_path / "out")
    assert res.exit_code == 1 and "00007 tour: differs" in res.output


def test_a_category_that_cannot_name_a_folder_is_refused(tmp_path):
    from kbr.curate.splits import Dataset, SplitError, Video, require_seqs

    ds = Dataset("slowtv", 10.0, [Video("a", "00000", "../up", "ok"), Video("b", "00001", "all", "ok")])
    with pytest.raises(SplitError) as e:
        require_seqs(ds, tmp_path)
    assert [p.split(": ", 1)[1] for p in e.value.problems] == [
        "video 'a': category '../up' cannot name a split folder (1-64 of a-z 0-9 . _ -, not 'all')",
        "video 'b': category 'all' cannot name a split folder (1-64 of a-z 0-9 . _ -, not 'all')"]
