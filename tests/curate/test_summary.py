"""The run summary a user reads: why each row failed, and videos left without train or val frames."""

from __future__ import annotations

import json

import pyarrow as pa
from rich.console import Console

from kbr.curate.report import MAX_LISTED, print_summary, split_warning, stats
from tests.helpers import curate, tables, write_manifest

QUICK = ["--keep", "10", "--every", "25", "--retries", "0"]


def _local_rows(videos, rows: dict[str, str]) -> list[dict]:
    return [{"video_id": vid, "path": str(videos[name].path) if name in videos else f"/nonexistent/{name}.mp4",
             "category": "natural", "subcategory": ""} for vid, name in rows.items()]


def test_failed_rows_print_their_reason(tmp_path, videos):
    manifest = write_manifest(tmp_path / "mix.csv", _local_rows(videos, {"good": "v25", "lost": "missing"}))
    short = write_manifest(tmp_path / "short.csv", _local_rows(videos, {"clip": "v30"}))

    res = curate("all", manifest, "--root", tmp_path / "data", "--trim-s", "2", "--split-gap", "5", *QUICK)
    assert res.exit_code == 1
    assert "lost: missing_file: path not found: /nonexistent/missing.mp4" in res.output

    res = curate("all", short, "--root", tmp_path / "data", *QUICK)  # 40 s clip, 300 s trimmed at each end
    assert res.exit_code == 1
    vt, _ = tables(tmp_path / "data", "short")
    error = vt.column("error")[0].as_py()
    assert vt.column("status")[0].as_py() == "too_short" and error
    assert f"clip: too_short: {error.splitlines()[0]}" in res.output
    s = json.loads((tmp_path / "data" / "short" / "report" / "stats.json").read_text())
    assert s["failures"] == [{"video_id": "clip", "status": "too_short", "error": error.splitlines()[0]}]


def test_a_video_without_val_frames_is_named_with_the_options_to_change(tmp_path, videos):
    manifest = write_manifest(tmp_path / "clip.csv", _local_rows(videos, {"clip": "v25"}))
    res = curate("all", manifest, "--root", tmp_path / "data", "--trim-s", "2", *QUICK)  # default gap 100
    assert res.exit_code == 0, res.output
    _, ft = tables(tmp_path / "data", "clip")
    splits = ft.column("split").to_pylist()
    assert splits.count("val") == 0 and splits.count("train") > 0
    out = " ".join(res.output.split())  # the console wraps long lines
    assert "warning: clip:" in out and "0 val" in out
    for option in ("--split-gap", "--trim-s", "--keep"):
        assert option in out
    s = json.loads((tmp_path / "data" / "clip" / "report" / "stats.json").read_text())
    assert s["empty_splits"] == {"clip": {"train": splits.count("train"), "val": 0, "gap": splits.count("gap")}}


def test_the_lists_are_capped():
    n = MAX_LISTED + 3
    videos = pa.table({"video_id": [f"v{i}" for i in range(n)], "status": ["not_found"] * n,
                       "error": [f"HTTP Error 404 [{i}]\nsecond line" for i in range(n)],
                       "duration_s": pa.array([None] * n, pa.float64())})
    frames = pa.table({"video_id": pa.array([], pa.string()), "category": pa.array([], pa.string()),
                       "split": pa.array([], pa.string())})
    s = stats(videos, frames, 10.0)
    console = Console(record=True, width=200)
    print_summary(s, "ds", console)
    text = console.export_text()
    assert "v0: not_found: HTTP Error 404 [0]" in text  # markup in an error is printed, not swallowed
    assert "second line" not in text and f"v{MAX_LISTED}:" not in text
    assert "... and 3 more failed rows" in text


def test_split_warning_names_the_options_of_the_kind():
    counts = {"train": 0, "val": 0, "gap": 100}
    slowtv = split_warning("a", counts, "slowtv", 100)
    assert "0 train / 0 val / 100 gap of 100" in slowtv and "--split-gap" in slowtv and "(100 frames" in slowtv
    assert "--shot-train-frac" in split_warning("a", counts, "cribstv")
