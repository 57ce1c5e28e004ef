"""Real-world footage through the real PyAV and the real pipeline: truncated downloads, start offsets, broken
timestamps, AVI codecs, odd sizes, variable frame rates, rotation and damaged files.

Ground truth comes from the fixture itself: every source frame carries its number in a code strip
(`read_code`), and the times a player shows each frame at come from the rendering or from plain PyAV.
"""

from __future__ import annotations

import json
import math
from bisect import bisect_right
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from kbr.curate.sampling import exact, grid_window, kept_blocks
from kbr.curate.video import duration, probe, sample_displayed
from kbr.eval.synth.clips import (
    Shot,
    read_code,
    remux,
    render_clip,
    render_tour,
    truncate,
)
from tests.helpers import FAST, curate, tables, url_rows, write_manifest

GRID = Fraction(10)


def shown(times: list[float], t: float) -> int:
    """The displayed-frame rule, written independently: the last frame with time <= t; the first before it."""
    return max(0, bisect_right(times, t + 1e-9) - 1)


def player_times(path: Path) -> dict[int, float]:
    """Source frame number -> its time (s from the stream start), by plain PyAV, for files whose
    presentation times increase in decoder order (checked)."""
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        out = [(read_code(f.to_ndarray(format="rgb24")), float((f.pts - (st.start_time or 0)) * st.time_base))
               for f in c.decode(st)]
    assert [t for _, t in out] == sorted(t for _, t in out)
    return dict(out)


def decoder_pts(path: Path) -> list[int]:
    with av.open(str(path)) as c:
        return [f.pts for f in c.decode(c.streams.video[0])]


def rows_of(root: Path, dataset: str, video_id: str) -> list[dict]:
    _, ft = tables(root, dataset)
    return [f for f in ft.to_pylist() if f["video_id"] == video_id]


def check_displayed(root: Path, frames: list[dict], truth: dict[int, float]) -> None:
    """Each stored image is the source frame shown at its tick, and its time_s is that frame's own time."""
    codes = sorted(truth)
    times = [truth[c] for c in codes]
    assert frames
    for f in frames:
        code = read_code(np.asarray(Image.open(root / f["path"]).convert("RGB")))
        assert code == codes[shown(times, f["frame"] / 10)], f
        assert f["time_s"] == pytest.approx(truth[code], abs=1e-6), f


def statuses(root: Path, dataset: str) -> dict[str, str]:
    vt, _ = tables(root, dataset)
    return dict(zip(vt.column("video_id").to_pylist(), vt.column("status").to_pylist()))


# -- 5: truncated files are never ok --------------------------------------------------------------------------


def test_truncated_tour_is_corrupt_in_cribstv(tmp_path):
    full, _ = render_tour(tmp_path / "tour.mp4", [Shot("pan", 60), Shot("pan", 60), Shot("pan", 60), Shot("pan", 60)],
                          fps=30, seed=5)
    cut = truncate(full.path, tmp_path / "cut.mp4", 0.5)  # header-first MP4: the index claims all 8 s
    assert probe(cut).duration_s == pytest.approx(8.0)
    manifest = write_manifest(tmp_path / "cribstv_cut.csv", [
        {"video_id": "full", "path": str(full.path), "category": "indoor"},
        {"video_id": "cut", "path": str(cut), "category": "indoor"}])
    res = curate("all", manifest, "--root", tmp_path / "d")
    assert res.exit_code == 1, res.output
    vt, ft = tables(tmp_path / "d", "cribstv_cut")
    assert statuses(tmp_path / "d", "cribstv_cut") == {"full": "ok", "cut": "corrupt"}
    error = vt.to_pylist()[1]["error"]
    assert error.startswith("truncated: decoding stops at") and "of 8.00 s" in error, error
    assert set(ft.column("video_id").to_pylist()) == {"full"}


def test_tour_less_than_1s_short_of_its_header_stays_ok(tmp_path):
    """Within the 1 s tolerance (`truncation_tolerance_s`) a file that ends a little early is not truncated."""
    full, _ = render_tour(tmp_path / "tour.mp4", [Shot("pan", 60), Shot("pan", 60), Shot("pan", 60), Shot("pan", 60)],
                          fps=30, seed=5)
    near = truncate(full.path, tmp_path / "near.mp4", 0.97)
    assert probe(near).duration_s == pytest.approx(8.0)
    decoded: list[int] = []
    with av.open(str(near)) as c:  # plain PyAV: where decoding of the cut file really stops
        try:
            for f in c.decode(c.streams.video[0]):
                decoded.append(read_code(f.to_ndarray(format="rgb24")))
        except av.error.FFmpegError:  # the cut packet
            pass
    end_s = (max(decoded) + 1) / 30
    assert 7.0 < end_s < 7.9, end_s  # short of its header, but by less than 1 s
    manifest = write_manifest(tmp_path / "cribstv_near.csv", [{"video_id": "near", "path": str(near),
                                                              "category": "indoor"}])
    res = curate("all", manifest, "--root", tmp_path / "d")
    assert res.exit_code == 0, res.output
    assert statuses(tmp_path / "d", "cribstv_near") == {"near": "ok"}
    frames = rows_of(tmp_path / "d", "cribstv_near", "near")
    check_displayed(tmp_path / "d", frames, {c: c / 30 for c in decoded})

def test_slowtv_truncation_inside_the_end_trim_is_corrupt(tmp_path, videos):
    src = videos["v25"].path  # 40 s, header first
    cut = truncate(src, tmp_path / "cut.mp4", 0.75)  # decodes to about 30 s; the kept frames end at 25 s
    rows = [{"video_id": vid, "path": str(p), "category": "natural", "trim_start_s": "2", "trim_end_s": "15"}
            for vid, p in (("full", src), ("cut", cut))]
    res = curate("all", write_manifest(tmp_path / "t.csv", rows), "--root", tmp_path / "d", "--keep", "10",
                 "--every", "25")
    assert res.exit_code == 1, res.output
    assert statuses(tmp_path / "d", "t") == {"full": "ok", "cut": "corrupt"}
    vt, _ = tables(tmp_path / "d", "t")
    assert vt.to_pylist()[1]["error"].startswith("truncated: decoding stops at")


def test_url_row_corrupt_in_three_downloads_becomes_corrupt_upstream(tmp_path, server):
    manifest = write_manifest(tmp_path / "u.csv", url_rows(server, {
        "good": "v25.mp4", "cut": "truncated/v25.mp4", "garbage": "garbage.mp4"}))
    root = tmp_path / "d"
    seen = []
    for _ in range(3):
        server.requests.clear()
        assert curate("all", manifest, "--root", root, *FAST).exit_code == 1
        seen.append((sorted(set(server.requests)), statuses(root, "u")))
    fetched = ["/garbage.mp4", "/truncated/v25.mp4"]
    assert seen[0] == (["/garbage.mp4", "/truncated/v25.mp4", "/v25.mp4"],
                       {"good": "ok", "cut": "corrupt", "garbage": "corrupt"})
    assert seen[1] == (fetched, {"good": "ok", "cut": "corrupt", "garbage": "corrupt"})
    assert seen[2] == (fetched, {"good": "ok", "cut": "corrupt_upstream", "garbage": "corrupt_upstream"})
    for vid in ("cut", "garbage"):
        rec = json.loads((root / "u" / "videos" / f"{vid}.json").read_text())
        assert rec["corrupt_downloads"] == 3 and "3 fresh downloads" in rec["error"]
    vt, _ = tables(root, "u")
    assert "truncated" in vt.to_pylist()[1]["error"]

    server.requests.clear()  # permanent now: not fetched again ...
    assert curate("all", manifest, "--root", root, *FAST).exit_code == 1
    assert server.requests == []
    server.requests.clear()  # ... unless asked
    assert curate("all", manifest, "--root", root, *FAST, "--retry-failed").exit_code == 1
    assert sorted(set(server.requests)) == fetched
    assert statuses(root, "u")["cut"] == "corrupt_upstream"


# -- 6: start offsets -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def late_starts(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("late")
    base = render_clip(folder / "base.mp4", fps=25, duration_s=6, gop=25, bframes=0).path
    avi = render_clip(folder / "base.avi", fps=25, duration_s=6, gop=25, bframes=0).path
    return {
        # packets remuxed with a start offset: AVI keeps it as frame positions, the first frame is at 0.52 s
        "avi_offset": remux(avi, folder / "offset.avi", offset_s=0.5),
        # MPEG-4 Part 2 with B-frames in AVI: the first frame's pts is one frame after the start
        "avi_bframes": render_clip(folder / "m4b.avi", codec="mpeg4", fps=25, duration_s=6, bframes=2).path,
        # a stream copied from between two keyframes: nothing decodes before the next keyframe (0.6 s)
        "cut_gop": remux(base, folder / "cut_gop.mp4", drop_first=10),
    }


@pytest.mark.parametrize("name", ["avi_offset", "avi_bframes", "cut_gop"])
def test_first_frame_after_the_stream_start(late_starts, name):
    path = late_starts[name]
    truth = player_times(path)
    assert min(truth.values()) > 0  # the fixture really starts late
    window = grid_window(duration(path), exact(0), exact(0), GRID)
    got = list(sample_displayed(path, kept_blocks(window, GRID, 5, 10), min_seek_gap_s=0.2))
    assert got[0][0].frame == 0
    codes = sorted(truth)
    times = [truth[c] for c in codes]
    for tick, t, frame in got:
        code = read_code(frame.to_ndarray(format="rgb24"))
        assert code == codes[shown(times, float(tick.t))] and float(t) == pytest.approx(truth[code])
    assert float(got[0][1]) == min(truth.values())  # before the first frame: the first frame, at its own time


def test_late_start_through_the_pipeline_with_trim_0(tmp_path, late_starts):
    rows = [{"video_id": name, "path": str(p), "category": "natural"} for name, p in late_starts.items()]
    res = curate("all", write_manifest(tmp_path / "late.csv", rows), "--root", tmp_path / "d", "--trim-s", "0",
                 "--keep", "10", "--every", "20")
    assert res.exit_code == 0, res.output
    for name, path in late_starts.items():
        frames = rows_of(tmp_path / "d", "late", name)
        assert frames[0]["frame"] == 0
        check_displayed(tmp_path / "d", frames, player_times(path))


# -- 7: broken timestamps -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pts_from_dts(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("ptsdts")
    good = render_clip(folder / "good.mp4", fps=25, duration_s=12, gop=25, bframes=3).path
    return {"good": good, "bad_mp4": remux(good, folder / "bad.mp4", pts_from_dts=True),
            "bad_mkv": remux(good, folder / "bad.mkv", pts_from_dts=True)}


def test_pts_equal_dts_fixture_is_really_broken(pts_from_dts):
    for name in ("bad_mp4", "bad_mkv"):
        pts = decoder_pts(pts_from_dts[name])
        assert pts != sorted(pts) and len(pts) == 300, name
    assert decoder_pts(pts_from_dts["good"]) == sorted(decoder_pts(pts_from_dts["good"]))


@pytest.mark.parametrize("name", ["good", "bad_mp4", "bad_mkv"])
def test_repaired_times_are_the_shown_frames(pts_from_dts, name):
    path = pts_from_dts[name]
    blocks = kept_blocks(grid_window(duration(path), exact(1), exact(1), GRID), GRID, 7, 30)
    runs = []
    for seek in (True, False):
        info: dict = {}
        runs.append([(tick.frame, float(t), read_code(fr.to_ndarray(format="rgb24"))) for tick, t, fr in
                     sample_displayed(path, blocks, seek=seek, min_seek_gap_s=0.5, info=info)])
        assert info["ts_repaired"] is (name != "good")
    assert runs[0] == runs[1]  # seeking into a repaired stream lands on the same frames
    for k, t, code in runs[0]:
        assert code == math.floor(k / 10 * 25 + 1e-9) and t == pytest.approx(code / 25)


def test_ts_repaired_in_the_index(tmp_path, pts_from_dts):
    rows = [{"video_id": name, "path": str(p), "category": "natural"} for name, p in pts_from_dts.items()]
    res = curate("all", write_manifest(tmp_path / "ts.csv", rows), "--root", tmp_path / "d", "--trim-s", "1",
                 "--keep", "10", "--every", "25")
    assert res.exit_code == 0, res.output
    vt, _ = tables(tmp_path / "d", "ts")
    assert vt.schema.field("ts_repaired").type == "bool"
    assert dict(zip(vt.column("video_id").to_pylist(), vt.column("ts_repaired").to_pylist())) == {
        "good": False, "bad_mp4": True, "bad_mkv": True}
    truth = {c: c / 25 for c in range(300)}
    for name in pts_from_dts:
        check_displayed(tmp_path / "d", rows_of(tmp_path / "d", "ts", name), truth)


def test_h264_with_b_frames_in_avi(tmp_path):
    """AVI keeps no presentation times: FFmpeg makes them up in decode order, the classic pts = dts case."""
    path = render_clip(tmp_path / "b.avi", fps=25, duration_s=8, bframes=3).path
    pts = decoder_pts(path)
    assert pts != sorted(pts)
    res = curate("all", write_manifest(tmp_path / "avi.csv", [{"video_id": "b", "path": str(path),
                                                              "category": "natural"}]),
                 "--root", tmp_path / "d", "--trim-s", "0", "--keep", "10", "--every", "20")
    assert res.exit_code == 0, res.output
    vt, _ = tables(tmp_path / "d", "avi")
    assert vt.column("ts_repaired").to_pylist() == [True]
    # the stream starts one frame late (B-frame delay): frame c is shown from (c + 1) / 25 s
    check_displayed(tmp_path / "d", rows_of(tmp_path / "d", "avi", "b"), {c: (c + 1) / 25 for c in range(200)})
