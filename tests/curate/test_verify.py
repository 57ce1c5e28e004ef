"""``kbr curate verify``: every stored image decoded; damaged videos marked, and repaired from a good source."""

from __future__ import annotations

import json
import shutil

from tests.helpers import curate, tables, write_manifest

FAST = ["--trim-s", "2", "--keep", "10", "--every", "25", "--split-gap", "5"]


def _halve(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a JPEG cut in half: its size is not 0, stat says nothing


def test_verify_marks_a_cut_image_and_repair_redoes_its_video_alone(tmp_path, videos):
    src = tmp_path / "b.mp4"
    shutil.copyfile(videos["v30"].path, src)
    m = write_manifest(tmp_path / "ver.csv", [{"video_id": "a", "path": str(videos["v25"].path), "category": "n"},
                                              {"video_id": "b", "path": str(src), "category": "n"}])
    root = tmp_path / "d"
    assert curate("all", m, "--root", root, *FAST).exit_code == 0
    data = root / "ver"
    res = curate("verify", data)
    assert res.exit_code == 0, res.output
    assert res.output.splitlines()[0].startswith("verify: 300 images decoded in ") and "all good" in res.output
    vt0, ft0 = tables(root, "ver")
    paths = {v: [f["path"] for f in ft0.to_pylist() if f["video_id"] == v] for v in ("a", "b")}
    a_images = {p: (root / p).stat().st_mtime_ns for p in paths["a"]}

    _halve(root / paths["b"][7])
    assert curate("all", m, "--root", root).exit_code == 0  # the stat check alone sees nothing wrong
    res = curate("verify", data)
    assert res.exit_code == 1, res.output
    assert f"b: 1 images fail (first: {paths['b'][7]} does not decode" in res.output
    vt, ft = tables(root, "ver")
    assert vt.column("status").to_pylist() == ["ok", "not_extracted"]
    assert "1 of 150 images do not decode" in vt.column("error").to_pylist()[1]
    assert set(ft.column("video_id").to_pylist()) == {"a"}  # training never sees the damaged video
    report = json.loads((data / "report" / "verify.json").read_text())
    assert report["bad"]["b"]["images"] == 1 and report["images"] == 300

    res = curate("verify", data, "--repair")
    assert res.exit_code == 0, res.output
    assert "b: repaired" in res.output
    vt, ft = tables(root, "ver")
    assert ft.equals(ft0) and vt.column("status").to_pylist() == ["ok", "ok"]
    assert {p: (root / p).stat().st_mtime_ns for p in paths["a"]} == a_images  # a was not touched
    assert curate("verify", data).exit_code == 0


def test_verify_leaves_a_video_marked_when_its_source_changed(tmp_path, videos):
    src = tmp_path / "a.mp4"
    shutil.copyfile(videos["v25"].path, src)
    m = write_manifest(tmp_path / "chg.csv", [{"video_id": "a", "path": str(src), "category": "n"}])
    root = tmp_path / "d"
    assert curate("all", m, "--root", root, *FAST).exit_code == 0
    _, ft = tables(root, "chg")
    _halve(root / ft.column("path").to_pylist()[0])
    shutil.copyfile(videos["v30"].path, src)  # not the file the frames were made from
    res = curate("verify", root / "chg", "--repair")
    assert res.exit_code == 1, res.output
    assert "a: still damaged: its source is missing or changed" in res.output
    vt, _ = tables(root, "chg")
    assert vt.column("status").to_pylist() == ["not_extracted"]


def test_verify_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    res = curate("verify", tmp_path)
    assert res.exit_code == 2
    assert res.output.strip() == (f"error: {tmp_path}: no index/frames.parquet (pass ROOT/<dataset> of a curated "
                                  "dataset)")


def test_verify_rebuilds_index_tables_of_two_builds(tmp_path, videos):
    import pyarrow.parquet as pq

    from kbr.curate.index import index_problem

    m = write_manifest(tmp_path / "two.csv", [{"video_id": "a", "path": str(videos["v25"].path), "category": "n"}])
    root = tmp_path / "d"
    assert curate("all", m, "--root", root, *FAST).exit_code == 0
    index = root / "two" / "index"
    old = pq.read_table(index / "videos.parquet")
    assert curate("index", m, "--root", root, "--split-gap", "3").exit_code == 0
    pq.write_table(old, index / "videos.parquet")  # as if killed between the renames of one build
    assert "different index builds" in index_problem(root, "two")
    res = curate("verify", root / "two")
    assert res.exit_code == 0 and "come from different index builds" in res.output and "): rebuilt" in res.output
    assert index_problem(root, "two") is None
