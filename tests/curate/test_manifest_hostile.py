"""Manifests that were read wrong in silence: a Unicode line break inside a field, misspelled, extra or duplicate
columns, a device or FIFO as ``path``, and ``validate`` passing a row whose local file is not there."""

from __future__ import annotations

import os

import pytest

from kbr.curate.manifest import ManifestError, read_manifest
from tests.curate.test_input import refused
from tests.helpers import curate


@pytest.mark.parametrize("sep", ["\u2028", "\x0c", "\x85", "\u2029", "\x1c"])
def test_a_unicode_line_break_inside_a_field_never_splits_a_row(tmp_path, sep):
    m = tmp_path / "m.csv"
    m.write_text(f"video_id,url,category,subcategory,trim_start_s,trim_end_s\n"
                 f"abc,https://e.com/abc,natural,a{sep}b,12,7\n", encoding="utf-8")
    rows = read_manifest(m)
    assert len(rows) == 1 and rows[0].trim_start_s == 12 and rows[0].trim_end_s == 7
    assert rows[0].subcategory == f"a{sep}b"
    m.write_text(f"video_id,url,category\nabc,https://e.com/a{sep}bc,natural\n", encoding="utf-8")
    refused(curate("validate", m), "m.csv:2: url", "line break or control character")


def test_a_misspelled_column_names_the_nearest(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text("video_id,url,category,trim_strat_s\nabc,https://e.com/abc,natural,12\n")
    refused(curate("validate", m), "m.csv:1: unknown column 'trim_strat_s'", "did you mean 'trim_start_s'?")


def test_duplicate_unnamed_and_extra_columns_are_refused(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text("video_id,url,category,url\nabc,https://e.com/abc,natural,https://e.com/x\n")
    refused(curate("validate", m), "m.csv:1: column 'url' appears twice (columns 2 and 4)")
    m.write_text("video_id,url,category,\nabc,https://e.com/abc,natural,\n")
    refused(curate("validate", m), "m.csv:1: column 4 has no name")
    m.write_text("video_id,url,category\nabc,https://e.com/abc,natural,12\n")
    refused(curate("validate", m), "m.csv:2: 4 fields, the header has 3 columns")


def test_a_device_or_fifo_as_path_is_refused_by_name(tmp_path):
    fifo = tmp_path / "pipe.mp4"
    os.mkfifo(fifo)
    for path in ("/dev/zero", str(fifo)):
        m = tmp_path / "m.csv"
        m.write_text(f"video_id,path,category\nabc,{path},natural\n")
        with pytest.raises(ManifestError) as e:
            read_manifest(m)
        assert e.value.problems == [f"{m}:2: path {path!r} is not a regular file (a device, FIFO or socket), not a "
                                    "video file"]


def test_validate_refuses_a_row_whose_local_file_is_missing(tmp_path):
    (tmp_path / "here.mp4").write_bytes(b"x")
    m = tmp_path / "m.csv"
    m.write_text("video_id,path,category\nabc,here.mp4,natural\nabd,gone.mp4,natural\n")
    refused(curate("validate", m), "m.csv:3: path", "gone.mp4", "not found")
    assert len(read_manifest(m)) == 2  # a run takes it: the row becomes a missing_file failure, the others carry on
