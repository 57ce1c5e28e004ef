from pathlib import Path

import pytest

from kbr.curate.manifest import ManifestError, read_manifest, youtube_id
from tests.helpers import write_manifest

REPO = Path(__file__).resolve().parents[2]
GOOD = {"video_id": "oSmUI3m2kLk", "url": "https://www.youtube.com/watch?v=oSmUI3m2kLk",
        "category": "natural", "subcategory": ""}


def refused(tmp_path, rows, columns=None) -> list[str]:
    with pytest.raises(ManifestError) as e:
        read_manifest(write_manifest(tmp_path / "m.csv", rows, columns))
    return e.value.problems


def test_slowtv_manifest_has_the_40_published_videos():
    rows = read_manifest(REPO / "manifests" / "slowtv.csv")
    assert len(rows) == 40
    cats = [r.category for r in rows]
    assert (cats.count("natural"), cats.count("driving"), cats.count("underwater")) == (28, 9, 3)
    assert [r.seq for r in rows] == [f"{i:05d}" for i in range(40)]
    assert all(youtube_id(r.url) == r.video_id for r in rows)


def test_youtube_id_forms():
    assert youtube_id("https://youtu.be/oSmUI3m2kLk?t=3") == "oSmUI3m2kLk"
    assert youtube_id("https://www.youtube.com/watch?feature=x&v=oSmUI3m2kLk") == "oSmUI3m2kLk"
    assert youtube_id("https://www.youtube.com/shorts/oSmUI3m2kLk") == "oSmUI3m2kLk"
    assert youtube_id("http://127.0.0.1:8000/v.mp4") is None


def test_good_rows_with_overrides_and_local_path(tmp_path):
    rows = read_manifest(write_manifest(tmp_path / "m.csv", [
        {**GOOD, "path": "", "trim_start_s": "12.5", "trim_end_s": ""},
        {"video_id": "local_1", "url": "", "path": "clips/a.mp4", "category": "driving", "subcategory": "",
         "trim_start_s": "0", "trim_end_s": "0"},
    ]))
    assert rows[0].trim_start_s == 12.5 and rows[0].trim_end_s is None and rows[0].path is None
    assert rows[1].path == tmp_path / "clips" / "a.mp4" and rows[1].url is None and rows[1].trim_end_s == 0


def test_duplicate_id_names_both_lines(tmp_path):
    (msg,) = refused(tmp_path, [GOOD, GOOD])
    assert msg.endswith("m.csv:3: duplicate video_id 'oSmUI3m2kLk' (first on line 2)")


@pytest.mark.parametrize("vid", ["../etc", "a b", "x/y", "", "a" * 65, "é"])
def test_unsafe_ids_are_refused(tmp_path, vid):
    (msg,) = refused(tmp_path, [{**GOOD, "video_id": vid, "url": "https://example.com/v.mp4"}])
    assert ":2: video_id" in msg and "not a safe file name" in msg


def test_id_must_match_youtube_v(tmp_path):
    (msg,) = refused(tmp_path, [{**GOOD, "video_id": "XCeeGLx_zX4"}])
    assert ":2: video_id 'XCeeGLx_zX4' disagrees with the url's id 'oSmUI3m2kLk'" in msg


@pytest.mark.parametrize("url", ["ftp://example.com/v.mp4", "file:///etc/passwd", "youtube.com/watch?v=x"])
def test_only_http_schemes(tmp_path, url):
    (msg,) = refused(tmp_path, [{**GOOD, "url": url}])
    assert ":2: url scheme" in msg and "is not http or https" in msg


def test_youtube_url_without_id(tmp_path):
    (msg,) = refused(tmp_path, [{**GOOD, "url": "https://www.youtube.com/watch?list=abc"}])
    assert "holds no valid YouTube video id" in msg


def test_missing_columns(tmp_path):
    (msg,) = refused(tmp_path, [{"video_id": "a", "category": "x"}], ["video_id", "category"])
    assert msg.endswith("m.csv:1: missing column(s): url or path")
    (msg,) = refused(tmp_path, [{"video_id": "a", "url": "https://e.com/a"}], ["video_id", "url"])
    assert "missing column(s): category" in msg


def test_url_and_path_both_or_neither(tmp_path):
    problems = refused(tmp_path, [{**GOOD, "path": "a.mp4"}, {**GOOD, "video_id": "b", "url": "", "path": ""}])
    assert [p.split(": ", 1)[1] for p in problems] == ["give exactly one of url or path"] * 2


def test_bad_trim_and_every_problem_reported_at_once(tmp_path):
    problems = refused(tmp_path, [{**GOOD, "trim_start_s": "-1"}, {**GOOD, "video_id": "b", "category": "",
                                                                   "url": "https://e.com/b", "trim_end_s": "x"}])
    assert len(problems) == 3
    assert ":2: trim_start_s '-1' must be >= 0" in problems[0]
    assert ":3: category is empty" in problems[1] and ":3: trim_end_s 'x' is not a number" in problems[2]


def test_unreadable_manifest(tmp_path):
    with pytest.raises(ManifestError, match="cannot read manifest"):
        read_manifest(tmp_path / "nope.csv")


def test_relative_manifest_gives_absolute_local_paths(tmp_path, monkeypatch):
    (tmp_path / "m").mkdir()
    write_manifest(tmp_path / "m" / "x.csv", [{"video_id": "a", "path": "clip.mp4", "category": "natural"}])
    monkeypatch.chdir(tmp_path)
    (row,) = read_manifest(Path("m/x.csv"))
    assert row.path == tmp_path / "m" / "clip.mp4" and row.path.is_absolute()


def test_comment_lines_keep_file_line_numbers(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text("# a comment\nvideo_id,url,category\n# template: x,https://e.com/x,natural\nbad id,https://e.com/b,n\n")
    with pytest.raises(ManifestError, match=r"c.csv:4: video_id 'bad id'"):
        read_manifest(p)
    p.write_text("# only comments\nvideo_id,url,category\n")
    with pytest.raises(ManifestError, match="has no rows"):
        read_manifest(p)
