"""``kbr curate verify`` on a full disk, a read-only dataset, swapped frame folders, a hand-edited or non-Parquet
index: one line each, never "all good" when it is not, never a traceback."""

from __future__ import annotations

import os
import shutil
import subprocess

import pyarrow.parquet as pq
import pytest

from tests.helpers import curate, tables, write_manifest

FAST = ["--trim-s", "2", "--keep", "10", "--every", "25", "--split-gap", "5"]


@pytest.fixture()
def disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("a full or read-only disk needs a tmpfs mount (root)")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def _dataset(tmp_path, videos, root, name="ver"):
    m = write_manifest(tmp_path / f"{name}.csv", [{"video_id": "a", "path": str(videos["v25"].path), "category": "n"},
                                                  {"video_id": "b", "path": str(videos["v30"].path), "category": "n"}])
    assert curate("all", m, "--root", root, *FAST).exit_code == 0
    return root / name


def _halve(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _clean(res) -> str:
    assert "Traceback" not in res.output and res.exception is None or isinstance(res.exception, SystemExit), res.output
    return res.output


def test_verify_on_a_full_disk_says_so_in_one_line(tmp_path, videos, disk):
    data = _dataset(tmp_path, videos, disk)
    _, ft = tables(disk, "ver")
    _halve(disk / ft.column("path")[3].as_py())
    st = os.statvfs(disk)
    with open(disk / "filler", "wb") as f:
        try:
            f.write(b"\0" * (st.f_bavail * st.f_frsize))
        except OSError:
            pass
    res = curate("verify", data)
    out = _clean(res)
    assert res.exit_code == 1, out
    assert "a: 1 images fail" in out and "could not be written (No space left on device)" in out, out
    (disk / "filler").unlink()
    res = curate("verify", data)  # space again: now it is marked
    assert res.exit_code == 1 and tables(disk, "ver")[0].column("status").to_pylist() == ["not_extracted", "ok"]


def test_a_read_only_dataset_is_checked(tmp_path, videos, disk):
    data = _dataset(tmp_path, videos, disk)
    _, ft = tables(disk, "ver")
    assert subprocess.run(["mount", "-o", "remount,ro", str(disk)]).returncode == 0
    res = curate("verify", data)
    assert res.exit_code == 0 and "all good" in _clean(res) and "read-only" in res.output, res.output
    subprocess.run(["mount", "-o", "remount,rw", str(disk)], check=True)
    _halve(disk / ft.column("path")[3].as_py())
    subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
    res = curate("verify", data)
    assert res.exit_code == 1 and "a: 1 images fail" in _clean(res) and "nothing marked" in res.output, res.output


def test_swapped_frame_folders_are_found(tmp_path, videos):
    data = _dataset(tmp_path, videos, tmp_path / "d")
    frames = data / "frames"
    (frames / "a").rename(frames / "x")
    (frames / "b").rename(frames / "a")
    (frames / "x").rename(frames / "b")
    res = curate("verify", data)
    assert res.exit_code == 1 and "all good" not in _clean(res), res.output
    assert "a: still damaged: stale by its records" in res.output and "b: still damaged" in res.output, res.output
    vt, ft = tables(tmp_path / "d", "ver")
    assert "ok" not in vt.column("status").to_pylist() and ft.num_rows == 0  # never trained on
    assert curate("all", tmp_path / "ver.csv", "--root", tmp_path / "d").exit_code == 0  # extracted again
    assert curate("verify", data).exit_code == 0


def test_swapped_folders_of_one_source_are_found(tmp_path, videos):
    """Two rows of one file: the checksums agree, the part files name the other video."""
    m = write_manifest(tmp_path / "one.csv", [{"video_id": v, "path": str(videos["v25"].path), "category": "n"}
                                              for v in ("a", "b")])
    root = tmp_path / "d"
    assert curate("all", m, "--root", root, *FAST).exit_code == 0
    frames = root / "one" / "frames"
    (frames / "a").rename(frames / "x")
    (frames / "b").rename(frames / "a")
    (frames / "x").rename(frames / "b")
    res = curate("verify", root / "one")
    assert res.exit_code == 1 and "is the part file of 'b', not of 'a'" in _clean(res), res.output
    assert "ok" not in tables(root, "one")[0].column("status").to_pylist()


@pytest.mark.parametrize("edit", ["drop_row", "drop_split", "swap_paths"])
def test_a_hand_edited_frames_index_is_rebuilt(tmp_path, videos, edit):
    data = _dataset(tmp_path, videos, tmp_path / "d")
    path = data / "index" / "frames.parquet"
    good = pq.read_table(path)
    if edit == "drop_row":
        bad, said = good.slice(1), f"has {good.num_rows - 1} rows, the committed records {good.num_rows}"
    elif edit == "drop_split":
        bad, said = good.drop_columns(["split"]), "has no column 'split'"
    else:
        paths = good.column("path").to_pylist()
        paths[0], paths[1] = paths[1], paths[0]
        bad, said = good.set_column(good.schema.get_field_index("path"), "path", [paths]), "row 1: path is"
    pq.write_table(bad, path)
    res = curate("verify", data)
    assert "all good" not in _clean(res) and said in res.output and "rebuilt" in res.output, res.output
    assert pq.read_table(path).equals(good)


def test_a_non_parquet_index_is_one_line_everywhere(tmp_path, videos):
    data = _dataset(tmp_path, videos, tmp_path / "d")
    frames, vids = data / "index" / "frames.parquet", data / "index" / "videos.parquet"
    good = pq.read_table(frames)
    frames.write_text('{"not": "parquet"}')
    for args in (("export-splits", data, "--out", tmp_path / "out"), ("check-splits", data, tmp_path / "sp")):
        res = curate(*args)
        assert res.exit_code == 2 and "frames.parquet: not a readable Parquet table" in _clean(res), res.output
    res = curate("verify", data)
    assert res.exit_code == 0 and "frames.parquet: not a readable Parquet table" in _clean(res), res.output
    assert pq.read_table(frames).equals(good)
    shutil.copyfile(frames, tmp_path / "keep.parquet")
    vids.write_bytes(b"PAR1garbagePAR1")
    res = curate("verify", data)
    assert res.exit_code == 2 and "videos.parquet: not a readable Parquet table" in _clean(res), res.output
    res = curate("export-splits", data, "--out", tmp_path / "out2")
    assert res.exit_code == 2 and "videos.parquet" in _clean(res), res.output
