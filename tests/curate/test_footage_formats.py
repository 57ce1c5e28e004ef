"""Real-world footage, continued: the containers and codecs users have (AVI codecs, odd sizes), rotation, variable
frame rates, damaged files and timestamps that go back (see test_footage.py for the fixtures' ground truth)."""


import io
import json
from fractions import Fraction

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from kbr.curate.sampling import exact, grid_window, kept_blocks
from kbr.curate.status import PERMANENT, RERUN, TRANSIENT
from kbr.curate.video import VideoError, duration, probe, sample_displayed, upright
from kbr.eval.synth.clips import (
    damage,
    read_code,
    render_clip,
    render_phone_clip,
)
from tests.curate.test_footage import check_displayed, decoder_pts, player_times, rows_of, statuses
from tests.helpers import curate, tables, write_manifest

GRID = Fraction(10)


# -- 8: containers and codecs users have ----------------------------------------------------------------------


CLIPS = {  # video_id: (file, render_clip arguments, vcodec)
    "mpeg4_avi": ("mpeg4.avi", {"codec": "mpeg4", "bframes": 2}, "mpeg4"),
    "msmpeg4_avi": ("msmpeg4.avi", {"codec": "msmpeg4v2"}, "msmpeg4v2"),
    "divx3_avi": ("divx3.avi", {"codec": "msmpeg4"}, "msmpeg4"),  # MS-MPEG4 v3 (fourcc MP43, DivX 3)
    "mjpeg_avi": ("mjpeg.avi", {"codec": "mjpeg"}, "mjpeg"),
    "cinepak_avi": ("cinepak.avi", {"codec": "cinepak"}, "cinepak"),
    "odd_mp4": ("odd.mp4", {"size": (322, 182)}, "h264"),
    "odd_mjpeg": ("odd_mjpeg.avi", {"codec": "mjpeg", "size": (321, 181)}, "mjpeg"),
}


def test_avi_codecs_and_odd_sizes(tmp_path):
    rows, sizes = [], {}
    for vid, (file, kw, _) in CLIPS.items():
        r = render_clip(tmp_path / file, fps=25, duration_s=6, **kw)
        sizes[vid] = r.size
        rows.append({"video_id": vid, "path": str(r.path), "category": "natural"})
    res = curate("all", write_manifest(tmp_path / "codecs.csv", rows), "--root", tmp_path / "d", "--trim-s", "0.5",
                 "--keep", "10", "--every", "15")
    assert res.exit_code == 0, res.output
    vt, _ = tables(tmp_path / "d", "codecs")
    for row in vt.to_pylist():
        vid = row["video_id"]
        assert row["status"] == "ok" and row["vcodec"] == CLIPS[vid][2]
        assert (row["width"], row["height"]) == sizes[vid] and row["ts_repaired"] is False
        frames = rows_of(tmp_path / "d", "codecs", vid)
        assert {(f["width"], f["height"]) for f in frames} == {sizes[vid]}
        assert Image.open(tmp_path / "d" / frames[0]["path"]).size == sizes[vid]
        check_displayed(tmp_path / "d", frames, player_times(tmp_path / CLIPS[vid][0]))


PIXEL_FORMATS = {  # file: render_clip arguments; each decodes to another pixel format
    "x264_420.mp4": {}, "x264_444.mp4": {"pix_fmt": "yuv444p"}, "x264_10bit.mkv": {"pix_fmt": "yuv420p10le"},
    "odd.mp4": {"size": (322, 182)}, "mjpeg.avi": {"codec": "mjpeg"}, "odd_mjpeg.avi": {"codec": "mjpeg",
    "size": (321, 181)}, "mpeg4.avi": {"codec": "mpeg4", "bframes": 2}, "cinepak.avi": {"codec": "cinepak"},
    "x264_720p.mp4": {"size": (1280, 720)},  # (wide enough for swscale's SIMD conversion)
}


def _jpeg(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=95)
    return buf.getvalue()


@pytest.mark.parametrize("file", list(PIXEL_FORMATS))
def test_upright_gives_pyav_to_image_pixels(tmp_path, file):
    """The stored images are what PyAV's to_image gives (the frames curated before upright stopped calling it)."""
    r = render_clip(tmp_path / file, fps=10, duration_s=1, **PIXEL_FORMATS[file])
    with av.open(str(r.path)) as c:
        frames = list(c.decode(c.streams.video[0]))
    assert frames
    for f in frames:
        img, ref = upright(f), f.to_image()
        assert img.mode == "RGB" and img.size == (f.width, f.height)
        assert np.array_equal(np.asarray(img), np.asarray(ref)), (file, f.format.name)
        padded = upright(f, padded=True)  # what the frame stage encodes as JPEG: the same file as to_image's
        assert padded.mode == "RGBX" and _jpeg(padded) == _jpeg(ref), (file, f.format.name)


@pytest.mark.parametrize("rotation", [-90, 90, 180])
def test_upright_turns_frames_as_a_player_does(tmp_path, rotation):
    r = render_clip(tmp_path / "r.mp4", fps=10, duration_s=1, size=(96, 160), rotation=rotation)
    p = probe(r.path)
    assert (p.width, p.height, p.rotation) == (96, 160, rotation % 360)
    with av.open(str(r.path)) as c:
        frames = list(c.decode(c.streams.video[0]))
    assert (frames[0].width, frames[0].height) == ((160, 96) if rotation % 180 else (96, 160))
    assert [read_code(np.asarray(upright(f))) for f in frames] == list(range(10))
    assert [upright(f).size for f in frames[:1]] == [(96, 160)]


def test_vfr_portrait_phone_clip(tmp_path):
    r = render_phone_clip(tmp_path / "phone.mp4", duration_s=8)
    res = curate("all", write_manifest(tmp_path / "phone.csv", [{"video_id": "p", "path": str(r.path),
                                                                "category": "natural"}]),
                 "--root", tmp_path / "d", "--trim-s", "0.5", "--keep", "10", "--every", "15")
    assert res.exit_code == 0, res.output
    vt, _ = tables(tmp_path / "d", "phone")
    row = vt.to_pylist()[0]
    assert (row["width"], row["height"]) == (180, 320) and row["status"] == "ok"
    frames = rows_of(tmp_path / "d", "phone", "p")
    assert {(f["width"], f["height"]) for f in frames} == {(180, 320)}
    check_displayed(tmp_path / "d", frames, dict(enumerate(r.pts_s)))  # upright: the code strip reads


def test_portrait_tour_k_is_for_the_stored_orientation(tmp_path):
    r = render_clip(tmp_path / "portrait.mp4", fps=30, duration_s=4, size=(180, 320), rotation=-90, detail=True,
                    gop=30)
    manifest = write_manifest(tmp_path / "cribstv_portrait.csv", [{"video_id": "p", "path": str(r.path),
                                                                  "category": "indoor"}])
    res = curate("all", manifest, "--root", tmp_path / "d", "--static-px", "0")
    assert res.exit_code == 0, res.output
    vt, ft = tables(tmp_path / "d", "cribstv_portrait")
    row = vt.to_pylist()[0]
    assert (row["width"], row["height"], row["cx"], row["cy"]) == (180, 320, 90.0, 160.0)
    assert ft.num_rows > 0 and {(f["width"], f["height"], f["cx"], f["cy"]) for f in ft.to_pylist()} == {
        (180, 320, 90.0, 160.0)}
    check_displayed(tmp_path / "d", ft.to_pylist(), dict(enumerate(r.pts_s)))


def test_damaged_files_end_as_ok_or_a_named_failure(tmp_path):
    mp4 = render_clip(tmp_path / "src.mp4", fps=25, duration_s=12, gop=25).path
    avi = render_clip(tmp_path / "src.avi", codec="mjpeg", fps=25, duration_s=12).path
    m4 = render_clip(tmp_path / "src_m4.avi", codec="mpeg4", fps=25, duration_s=12, bframes=2).path
    damaged = {
        "mp4_middle": damage(mp4, tmp_path / "a.mp4", 0.5, 2000),
        "mp4_small": damage(mp4, tmp_path / "b.mp4", 0.3, 64),
        "mp4_header": damage(mp4, tmp_path / "c.mp4", 0.01, 400),
        "mp4_tail": damage(mp4, tmp_path / "d.mp4", 0.97, 4000),
        "mjpeg_middle": damage(avi, tmp_path / "e.avi", 0.5, 3000),
        "mpeg4_middle": damage(m4, tmp_path / "f.avi", 0.5, 3000),
        "avi_index": damage(avi, tmp_path / "g.avi", 0.995, 10_000),
    }
    rows = [{"video_id": vid, "path": str(p), "category": "natural"} for vid, p in damaged.items()]
    res = curate("all", write_manifest(tmp_path / "dmg.csv", rows), "--root", tmp_path / "d", "--trim-s", "0",
                 "--keep", "10", "--every", "15")
    assert res.exit_code in (0, 1), res.output
    named = (PERMANENT | TRANSIENT | {"ok"}) - RERUN
    got = statuses(tmp_path / "d", "dmg")
    assert set(got) == set(damaged) and all(s in named for s in got.values()), got
    assert "corrupt" in got.values()  # zeroed bytes are noticed somewhere, not waved through everywhere
    for f in tables(tmp_path / "d", "dmg")[1].to_pylist():
        assert (tmp_path / "d" / f["path"]).stat().st_size > 0

    # the same files as CribsTV tours: shot detection must not crash on them either
    res = curate("all", write_manifest(tmp_path / "cribstv_dmg.csv", rows), "--root", tmp_path / "d")
    assert res.exit_code in (0, 1), res.output
    got = statuses(tmp_path / "d", "cribstv_dmg")
    assert all(s in named for s in got.values()), got


def test_timestamps_going_back_beyond_reordering_raise(tmp_path):
    """Two clips glued with the second's clock restarted: no frame order explains it, so no time is made up."""
    a = render_clip(tmp_path / "a.mp4", fps=25, duration_s=3, gop=25, bframes=0).path
    out = tmp_path / "glued.mkv"
    clips = [av.open(str(a)) for _ in range(2)]  # a muxed packet is used up: demux the clip twice
    with av.open(str(out), "w") as dst:
        first, second = ([p for p in c.demux(c.streams.video[0]) if p.dts is not None] for c in clips)
        ost = dst.add_stream_from_template(clips[0].streams.video[0])
        step, n = first[1].dts - first[0].dts, len(first)
        for i, p in enumerate(first + second):
            pts = p.pts if i < n else p.pts + step * 10  # the second clip starts at 0.4 s: back by 2.6 s
            p.pts, p.dts, p.stream = pts, (i - 2 * n) * step, ost  # dts only increase (and stay <= pts)
            dst.mux(p)
    for c in clips:
        c.close()
    assert decoder_pts(out) != sorted(decoder_pts(out))
    blocks = kept_blocks(grid_window(duration(out), exact(0), exact(0), GRID), GRID, 10, 10)
    with pytest.raises(VideoError, match="timestamps go back"):
        list(sample_displayed(out, blocks, seek=False))


def test_probe_record_is_for_the_stored_orientation(tmp_path):
    r = render_phone_clip(tmp_path / "phone.mp4", duration_s=2)
    res = curate("download", write_manifest(tmp_path / "pr.csv", [{"video_id": "p", "path": str(r.path),
                                                                   "category": "natural"}]), "--root", tmp_path / "d")
    assert res.exit_code == 0, res.output
    rec = json.loads((tmp_path / "d" / "pr" / "videos" / "p.json").read_text())
    assert (rec["width"], rec["height"]) == (180, 320)
    assert pq.read_table(tmp_path / "d" / "pr" / "index" / "videos.parquet").column("width").to_pylist() == [180]
