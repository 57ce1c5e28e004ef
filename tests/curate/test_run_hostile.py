"""Smaller faults of a run: typer's range errors, a report that cannot be written after the index was, another
``--kind`` over a curated dataset, a lock file deleted under a run."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from kbr.curate.util import run_lock
from kbr.eval.synth.clips import render_video
from tests.curate.test_input import refused
from tests.helpers import curate, tables, url_rows, write_manifest

QUICK = ["--trim-s", "0", "--keep", "10", "--every", "25", "--split-gap", "2"]


@pytest.fixture()
def clip_manifest(tmp_path):
    clip = render_video(tmp_path / "c.mp4", fps=25, duration_s=6, gop=50, seed=1).path
    return write_manifest(tmp_path / "slow.csv", [{"video_id": v, "path": str(clip), "category": "natural"}
                                                  for v in ("a", "b")])


@pytest.mark.parametrize("args, said", [(["--jobs", "0"], "--jobs 0: must be >= 1"),
                                        (["--retries", "-1"], "--retries -1: must be >= 0"),
                                        (["--jpeg-quality", "101"], "--jpeg-quality 101: must be between 1 and 100")])
def test_a_range_error_is_one_line(tmp_path, clip_manifest, args, said):
    refused(curate("all", clip_manifest, "--root", tmp_path / "d", *args), said)


def test_a_range_error_of_an_import_is_one_line(tmp_path):
    refused(curate("import", "kitti", tmp_path, "--splits", tmp_path, "--jobs", "0"), "--jobs 0: must be >= 1")


def test_a_report_that_cannot_be_written_never_says_the_index_was_not(tmp_path, clip_manifest):
    root = tmp_path / "d"
    (root / "slow" / "report" / "stats.json" / "x").mkdir(parents=True)  # stats.json cannot be replaced
    res = curate("all", clip_manifest, "--root", root, *QUICK)
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert "was not updated" not in res.output and "the index was updated, but" in res.output, res.output
    assert tables(root, "slow")[1].num_rows > 0  # the index is the new one


def test_another_kind_never_empties_a_curated_index(tmp_path, clip_manifest):
    root = tmp_path / "d"
    assert curate("all", clip_manifest, "--root", root, *QUICK).exit_code == 0
    before = pq.read_table(root / "slow" / "index" / "frames.parquet")
    for command in ("download", "index"):
        res = curate(command, clip_manifest, "--root", root, "--kind", "cribstv")
        assert res.exit_code == 2 and "was curated as slowtv" in res.output, res.output
    assert pq.read_table(root / "slow" / "index" / "frames.parquet").equals(before)


def test_a_deleted_lock_file_lets_no_second_run_in(tmp_path, clip_manifest):
    """The lock file removed while a run holds the dataset: a second run is still refused (exit 2), or waits."""
    root = tmp_path / "d"
    with run_lock(root / "slow") as lock:
        lock.unlink()
        res = curate("all", clip_manifest, "--root", root, *QUICK)
        assert res.exit_code == 2 and "another kbr curate run" in res.output, res.output
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1, res.output
        assert not (root / "slow" / "index").exists()
    assert curate("all", clip_manifest, "--root", root, *QUICK).exit_code == 0  # free once the holder is gone


def test_a_redirect_to_a_link_local_address_is_refused(tmp_path, server, videos):
    """A URL that redirects to a link-local address (any spelling) is refused like one written in the manifest;
    a redirect elsewhere is followed."""
    port = server.httpd.server_port
    rows = url_rows(server, {"meta": "redirect/169.254.169.254/latest/meta-data/",
                             "six": "redirect/[::ffff:169.254.169.254]/computeMetadata/v1/",
                             "fine": f"redirect/127.0.0.1:{port}/v25.mp4"})
    manifest = write_manifest(tmp_path / "rd.csv", rows)
    res = curate("download", manifest, "--root", tmp_path / "d", "--retries", "0", "--socket-timeout", "5")
    assert res.exit_code == 1, res.output  # (the loopback server's own tracebacks, a client gone, share stderr)
    got = {r["video_id"]: r for r in tables(tmp_path / "d", "rd")[0].to_pylist()}
    assert got["fine"]["status"] == "not_extracted", got["fine"]  # downloaded
    for vid, address in (("meta", "169.254.169.254"), ("six", "::ffff:169.254.169.254")):
        assert got[vid]["status"] == "link_local", got[vid]
        assert f"link-local address {address}" in got[vid]["error"], got[vid]
