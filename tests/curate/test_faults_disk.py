"""A full disk (issue 28): ``io_error`` rows and one summary line, the index files change as a pair, no temp left.

The disk is real: a small tmpfs mounted for the test (root only; skipped elsewhere), filled up to a chosen number
of free bytes, so the kernel itself answers ENOSPC to PyAV/Pillow, pyarrow and yt-dlp alike.
"""

from __future__ import annotations

import os
import subprocess

import pyarrow.parquet as pq
import pytest

from tests.helpers import curate, tables, url_rows, write_manifest

QUICK = ["--trim-s", "2", "--keep", "10", "--every", "25", "--split-gap", "5", "--retries", "0"]


@pytest.fixture()
def disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(mnt)], capture_output=True)
    if res.returncode != 0:
        pytest.skip("a full disk needs a tmpfs mount (root)")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(mnt, leave: int):
    """Fill the disk until `leave` bytes are free; returns the filler file (delete it to free the space)."""
    filler = mnt / "filler"
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize + (filler.stat().st_size if filler.exists() else 0)
    with open(filler, "wb") as f:
        f.truncate(0)
        f.write(b"\0" * max(0, free - leave))
    return filler


def _flat(output: str) -> str:
    return " ".join(output.split())


def _temps(root) -> list:
    return [p for p in root.rglob("*") if p.name.startswith(".tmp-")]


def test_a_full_disk_while_extracting_is_an_io_error_row_and_one_line(disk, tmp_path, videos):
    m = write_manifest(tmp_path / "full.csv", [{"video_id": v, "path": str(videos["v25"].path), "category": "n"}
                                               for v in ("a", "b")])
    root = disk / "d"
    filler = _fill(disk, 96 * 1024)  # room for the records and a few images, not for 300
    res = curate("all", m, "--root", root, *QUICK)
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output
    out = _flat(res.output)
    assert out.count("could not be written (io_error: the disk is full or failing)") == 1
    vt, ft = tables(root, "full")
    assert "io_error" in vt.column("status").to_pylist() and ft.num_rows < 300
    assert all("No space left on device" in e for s, e in zip(vt.column("status").to_pylist(),
                                                               vt.column("error").to_pylist()) if s == "io_error")
    assert _temps(root) == []  # no staging folder, no zero-byte temp file

    filler.unlink()
    res = curate("all", m, "--root", root, *QUICK)
    assert res.exit_code == 0, res.output
    vt, ft = tables(root, "full")
    assert vt.column("status").to_pylist() == ["ok", "ok"] and ft.num_rows == 300


def test_a_full_disk_while_writing_the_index_leaves_the_old_pair(disk, tmp_path, videos):
    rows = [{"video_id": f"v{i}", "path": str(videos["v25"].path), "category": "n"} for i in range(4)]
    m = write_manifest(tmp_path / "pair.csv", rows)
    root = disk / "d"
    assert curate("all", m, "--root", root, *QUICK).exit_code == 0
    index = root / "pair" / "index"
    before = {n: (index / n).read_bytes() for n in ("videos.parquet", "frames.parquet", "config.json")}
    # room for a new videos.parquet, not for frames.parquet too: a writer that renames each table when it is
    # written would leave a new videos beside an old frames
    room = -(-len(before["videos.parquet"]) // 4096) * 4096 + 1024
    filler = _fill(disk, room)
    res = curate("index", m, "--root", root, "--split-gap", "3")
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output
    out = _flat(res.output)
    assert out.count("error: the index under") == 1
    assert "was not updated (No space left on device); the previous one is kept" in out
    assert {n: (index / n).read_bytes() for n in before} == before  # neither changed
    assert _temps(root) == []

    from kbr.curate.index import index_problem

    filler.unlink()
    assert curate("index", m, "--root", root, "--split-gap", "3").exit_code == 0
    after = {n: (index / n).read_bytes() for n in before}
    assert after["videos.parquet"] != before["videos.parquet"] and after["frames.parquet"] != before["frames.parquet"]
    assert index_problem(root, "pair") is None
    meta = [pq.read_schema(index / f"{n}.parquet").metadata[b"kbr_index_generation"] for n in ("videos", "frames")]
    assert meta[0] == meta[1]


def test_a_full_disk_while_downloading_is_an_io_error_row(disk, tmp_path, server):
    server.httpd.handle_error = lambda *a: None  # the client hangs up mid-file: the server's trace is not ours
    m = write_manifest(tmp_path / "dl.csv", url_rows(server, {"a": "v25.mp4"}))
    root = disk / "d"
    filler = _fill(disk, 48 * 1024)  # less than the 130 kB video
    res = curate("download", m, "--root", root, "--retries", "0")
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output
    assert _flat(res.output).count("could not be written (io_error") == 1
    vt, _ = tables(root, "dl")
    assert vt.column("status").to_pylist() == ["io_error"]
    assert [p for p in _temps(root) if p.is_file() and p.stat().st_size == 0] == []
    filler.unlink()
    assert curate("download", m, "--root", root, "--retries", "0").exit_code == 0
