"""Smaller faults of a run: typer's range errors, a report that cannot be written after the index was, another
``--kind`` over a curated dataset, one killed worker with ``--worker-retries 0``."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from kbr.eval.synth.clips import render_video
from tests.curate.test_input import refused
from tests.helpers import curate, tables, write_manifest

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
