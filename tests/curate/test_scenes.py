"""CribsTV: shot detection, shot filters, manual rejects, contact sheets and the shot-level split."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from kbr.curate.cli import app
from kbr.curate.manifest import ManifestError
from kbr.curate.sampling import assign_shot_splits, shot_blocks, shot_ticks
from kbr.curate.shots.decide import read_rejects
from kbr.curate.shots.detect import Thresholds, flow_stats, sharpness, verdict
from kbr.eval.synth.clips import Shot, read_code, render_tour, texture
from tests.helpers import write_manifest

FPS = 30
TOUR = [Shot("pan", 90), Shot("static", 90), Shot("zoom", 90), Shot("blur", 90), Shot("pan", 90),
        Shot("pan", 18), Shot("pan", 75)]
EXPECTED = [None, "static", "zoom", "blur", None, "short", None]


@pytest.fixture(scope="module")
def tours(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tours")
    a, starts_a = render_tour(folder / "tour_a.mp4", TOUR, fps=FPS, seed=3)
    b, starts_b = render_tour(folder / "tour_b.mp4", [Shot("pan", 60), Shot("pan", 45), Shot("pan", 50),
                                                       Shot("static", 40)], fps=FPS, seed=11)
    return {"tour_a": (a, starts_a, TOUR), "tour_b": (b, starts_b, None)}


def curate(*args) -> object:
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def build(tmp_path, tours, *extra, name="cribstv_test"):
    rows = [{"video_id": vid, "path": str(r.path), "category": "indoor", "subcategory": "house"}
            for vid, (r, _, _) in tours.items()]
    manifest = write_manifest(tmp_path / f"{name}.csv", rows)
    res = curate("all", manifest, "--root", tmp_path / "d", *extra)
    idx = tmp_path / "d" / name / "index"
    return res, manifest, [pq.read_table(idx / f"{t}.parquet") for t in ("videos", "frames", "scenes")]


def test_tour_end_to_end(tmp_path, tours):
    res, manifest, (vt, ft, st) = build(tmp_path, tours)
    assert res.exit_code == 0, res.output
    scenes = [s for s in st.to_pylist() if s["video_id"] == "tour_a"]
    _, starts, shots = tours["tour_a"]
    # every cut found within one source frame
    assert len(scenes) == len(TOUR)
    for s, first, shot in zip(scenes, starts, shots):
        assert abs(s["start_s"] - first / FPS) <= 1 / FPS + 1e-9
        assert abs(s["end_s"] - (first + shot.n_frames) / FPS) <= 1 / FPS + 1e-9
    # the bad shots are rejected with the right reason, the good ones kept
    assert [s["reject_reason"] for s in scenes] == EXPECTED
    assert [s["keep"] for s in scenes] == [r is None for r in EXPECTED]
    # no kept frame lies outside its shot; 10 FPS inside every kept shot; one segment per shot
    frames = [f for f in ft.to_pylist() if f["video_id"] == "tour_a"]
    assert {f["segment"] for f in frames} == {0, 4, 6}
    for f in frames:
        src = read_code(np.asarray(Image.open(tmp_path / "d" / f["path"])))
        first, n = starts[f["segment"]], TOUR[f["segment"]].n_frames
        assert first <= src < first + n, (f, src)
        assert src == math.floor(f["frame"] / 10 * FPS + 1e-9)
    for seg in (0, 4, 6):
        ks = [f["frame"] for f in frames if f["segment"] == seg]
        assert ks == list(shot_ticks(starts[seg] / FPS, (starts[seg] + TOUR[seg].n_frames) / FPS, 0.1))
    assert [s["n_frames"] for s in scenes] == [sum(f["segment"] == i for f in frames) for i in range(len(TOUR))]
    # per-video shot split: 3 kept shots -> first 2 train, last val; the second video has its own val shot
    assert [s["split"] for s in scenes] == ["train", None, None, None, "train", None, "val"]
    b_splits = [s["split"] for s in st.to_pylist() if s["video_id"] == "tour_b"]
    assert b_splits == ["train", "train", "val", None]
    # CribsTV's fixed camera, scaled from 1280x720 to the stored 320x180
    row = vt.to_pylist()[0]
    assert (row["fx"], row["fy"], row["cx"], row["cy"], row["k_source"]) == (162.5, 162.5, 160.0, 90.0, "default")
    assert {(f["fx"], f["cx"]) for f in frames} == {(162.5, 160.0)}
    assert row["trim_start_s"] == 0.0
    # contact sheet
    contact = tmp_path / "d" / "cribstv_test" / "report" / "contact"
    page = (contact / "tour_a.html").read_text()
    assert "#1  3.0 s  reject: static" in page and "#2  3.0 s  reject: zoom" in page and "#0  3.0 s  keep" in page
    assert Image.open(contact / "tour_a.png").size[0] > 0
    assert all((tmp_path / "d" / s["thumbnail"]).is_file() for s in scenes)
    # each tile: first, middle and last frame; under them the score strip; no shot long enough for a hint
    assert page.count("<img") == 3 * len(TOUR) + 1 and 'src="tour_a/scores.png"' in page
    assert (contact / "tour_a" / "scores.png").is_file() and "long shot" not in page


def test_rejects_file_and_idempotent_rebuild(tmp_path, tours):
    res, manifest, (vt, ft, st) = build(tmp_path, tours)
    assert res.exit_code == 0
    images = sorted((tmp_path / "d").rglob("*.jpg"))
    stamps = [p.stat().st_mtime_ns for p in images]
    res, _, again = build(tmp_path, tours)  # rebuilding changes nothing
    assert res.exit_code == 0 and all(x.equals(y) for x, y in zip(again, (vt, ft, st)))
    assert [p.stat().st_mtime_ns for p in images] == stamps

    (tmp_path / "cribstv_test_rejects.csv").write_text("# reviewed\nvideo_id,scene,reason\ntour_a,4,people\n")
    res, _, (vt2, ft2, st2) = build(tmp_path, tours)
    assert res.exit_code == 0
    s4 = st2.to_pylist()[4]
    assert (s4["keep"], s4["reject_reason"], s4["note"], s4["n_frames"]) == (False, "manual", "people", 0)
    frames_a = [f for f in ft2.to_pylist() if f["video_id"] == "tour_a"]
    assert {f["segment"] for f in frames_a} == {0, 6}
    assert [s["split"] for s in st2.to_pylist()[:7]] == ["train", None, None, None, None, None, "val"]
    assert not (tmp_path / "d" / "cribstv_test" / "frames" / "tour_a" / "0004").exists()
    # tour_b was not touched by the reject
    b = [f for f in ft2.to_pylist() if f["video_id"] == "tour_b"]
    assert b == [f for f in ft.to_pylist() if f["video_id"] == "tour_b"]


def test_bad_rejects_file_is_refused(tmp_path, tours):
    (tmp_path / "cribstv_test_rejects.csv").write_text("video_id,scene,reason\ntour_a,four,x\n")
    manifest = write_manifest(tmp_path / "cribstv_test.csv", [
        {"video_id": "tour_a", "path": str(tours["tour_a"][0].path), "category": "indoor"}])
    res = curate("all", manifest, "--root", tmp_path / "d")
    assert res.exit_code == 2
    assert "cribstv_test_rejects.csv:2: scene 'four' is not a shot number" in res.output


def test_kind_option_overrides_the_file_name(tmp_path, tours):
    rows = [{"video_id": "tour_a", "path": str(tours["tour_a"][0].path), "category": "indoor"}]
    manifest = write_manifest(tmp_path / "tours.csv", rows)
    res = curate("all", manifest, "--root", tmp_path / "d", "--kind", "cribstv", "--detector", "content")
    assert res.exit_code == 0, res.output
    st = pq.read_table(tmp_path / "d" / "tours" / "index" / "scenes.parquet")
    assert [s["reject_reason"] for s in st.to_pylist()] == EXPECTED
    assert curate("all", manifest, "--root", tmp_path / "e", "--kind", "nope").exit_code == 2


def test_read_rejects(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("# comment\n\nvideo_id,scene,reason\nabc,3,\nabc,5,blurry people\n")
    assert read_rejects(p) == {("abc", 3): "manual", ("abc", 5): "blurry people"}
    p.write_text("video_id,reason\nabc,x\n")
    with pytest.raises(ManifestError, match="r.csv:1: missing column"):
        read_rejects(p)
    p.write_text("video_id,scene\n../x,1\n")
    with pytest.raises(ManifestError, match="r.csv:2: video_id '../x' is not a safe file name"):
        read_rejects(p)


def test_shot_ticks_and_blocks():
    assert list(shot_ticks(3.0, 6.0, 0.1)) == list(range(31, 59))  # 3.1 <= t < 5.9 s
    assert list(shot_ticks(3.0, 3.15, 0.1)) == []
    blocks = shot_blocks([(2, 1.0, 2.0), (5, 4.0, 4.15)], Fraction(10), 0.1)
    assert len(blocks) == 1 and {t.segment for t in blocks[0]} == {2} and blocks[0][0].frame == 11


def test_shot_split_per_video():
    assert assign_shot_splits(0) == []
    assert assign_shot_splits(1) == ["train"]
    assert assign_shot_splits(20) == ["train"] * 19 + ["val"]
    assert assign_shot_splits(3) == ["train", "train", "val"]


def shot(**kw):
    base = {"start_s": 0.0, "end_s": 3.0, "motion_px": 3.0, "zoom_ratio": 0.0, "zoom_r2": 0.9, "sharpness": [300.0]}
    return {**base, **kw}


def test_verdict_order_and_thresholds():
    t = Thresholds()
    assert verdict(shot(), t) is None
    assert verdict(shot(end_s=0.9), t) == "short"
    assert verdict(shot(motion_px=0.1), t) == "static"
    assert verdict(shot(motion_px=None), t) == "static"
    assert verdict(shot(sharpness=[5, 5, 300]), t) == "blur"
    assert verdict(shot(sharpness=[5, 300, 300]), t) is None
    assert verdict(shot(zoom_ratio=0.9), t) == "zoom"
    assert verdict(shot(zoom_ratio=0.9, zoom_r2=0.3), t) is None  # radial but not a similarity: parallax
    assert verdict(shot(zoom_ratio=0.9), Thresholds(zoom_ratio=0.95)) is None


def test_flow_stats_tells_pan_from_zoom():
    tex = np.asarray(Image.fromarray(texture(400, 260, seed=4, detail=True)).convert("L"))
    g0 = tex[30:210, 30:350]
    pan = tex[30:210, 34:354]  # 4 px to the left
    zoom = np.asarray(Image.fromarray(g0).resize((320, 180), Image.BILINEAR, box=(4.0, 2.25, 316.0, 177.75)))
    m_pan, z_pan, _ = flow_stats(g0, pan)
    m_zoom, z_zoom, inliers = flow_stats(g0, zoom)
    assert m_pan == pytest.approx(4.0, abs=0.3) and z_pan < 0.1
    assert z_zoom > 0.8 and inliers > 0.7
    assert flow_stats(g0, g0)[0] == pytest.approx(0.0, abs=0.05)
    assert flow_stats(np.full((180, 320), 128, np.uint8), np.full((180, 320), 128, np.uint8)) is None


def test_sharpness_ignores_a_small_sharp_overlay():
    from PIL import ImageFilter

    img = Image.fromarray(texture(320, 180, seed=2, detail=True)).convert("L")
    sharp = np.asarray(img)
    blurred = np.asarray(img.filter(ImageFilter.GaussianBlur(3))).copy()
    logo = blurred.copy()
    logo[:30, :60] = np.where((np.indices((30, 60)).sum(0) // 3) % 2, 255, 0)  # a crisp checkered logo
    assert sharpness(sharp) > 5 * sharpness(blurred)
    assert sharpness(logo) < 2 * sharpness(blurred) + 1
