"""CribsTV contact sheets: three frames per shot, the detector's score strip, and the hint for a missed cut."""

from __future__ import annotations

import hashlib
import html
import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from kbr.curate.shots.contact import SHEET_W, STRIP_H
from kbr.curate.shots.detect import missed_cut_hints
from kbr.eval.synth.clips import Shot, read_code, render_tour
from tests.helpers import curate, write_manifest

FPS = 30
# Noise-like textures of similar statistics (render_tour gives every shot its own seeded texture), 64x36 so
# that the pan between two textures changes almost as much as the cut: with seed 10 the default
# AdaptiveDetector (threshold 3) misses the last cut (adaptive_ratio 2.62, content_val about 50), merging the
# two 1 s pans into one 2 s shot, 4x the 0.5 s median. The short static shots are cut cleanly.
MISS_SEED = 10
MISS_TOUR = [Shot("static", 15)] * 5 + [Shot("pan", 30)] * 2
# at 64x36 every upscaled frame is soft: without --blur-var no shot is kept and the run exits 1
OPTS = ("--blur-var", "1")


@pytest.fixture(scope="module")
def missed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("missed")
    rendered, starts = render_tour(folder / "miss.mp4", MISS_TOUR, fps=FPS, size=(64, 36), seed=MISS_SEED)
    return rendered, starts


def run(tmp_path, rendered, *extra):
    manifest = write_manifest(tmp_path / "cribstv_miss.csv",
                              [{"video_id": "miss", "path": str(rendered.path), "category": "indoor"}])
    res = curate("all", manifest, "--root", tmp_path / "d", *OPTS, *extra)
    assert res.exit_code == 0, res.output
    data = tmp_path / "d" / "cribstv_miss"
    record = json.loads((data / "scenes" / "miss.json").read_text())
    return pq.read_table(data / "index" / "scenes.parquet").to_pylist(), record, data / "report" / "contact"


def starts_at(scenes: list[dict], t: float) -> bool:
    return any(abs(s["start_s"] - t) <= 1 / FPS + 1e-9 for s in scenes)


def test_missed_cut_shows_on_the_sheet_and_the_hint_finds_it(tmp_path, missed):
    rendered, starts = missed
    cut_s = starts[-1] / FPS
    scenes, record, contact = run(tmp_path, rendered)
    # the fixture still reproduces the miss: every other cut found, this one not
    assert all(starts_at(scenes, first / FPS) for first in starts[:-1])
    assert not starts_at(scenes, cut_s)
    long = [s for s in record["shots"] if s["hint"]]
    assert len(long) == 1 and long[0]["start_s"] < cut_s < long[0]["end_s"]
    # the hint is in scenes.parquet and in the run summary too (stats.json holds what the console printed)
    assert [s["scene"] for s in scenes if s["hint"]] == [long[0]["scene"]]
    summary = json.loads((contact.parent / "stats.json").read_text())["shots"]["hints"]
    assert summary == [f"miss #{long[0]['scene']}: {long[0]['hint']}"]
    shot = long[0]

    # the long shot's tile: first, middle and last sampled frame, three different files and images; its
    # first frame comes from before the missed cut and its last from after it
    names = shot["thumbnails"]
    assert len(names) == 3 and len(set(names)) == 3 and names[0] == shot["thumbnail"]
    imgs = [np.asarray(Image.open(contact / "miss" / n).convert("RGB")) for n in names]
    for a, b in ((0, 1), (1, 2), (0, 2)):
        assert np.abs(imgs[a].astype(int) - imgs[b].astype(int)).mean() > 5
    assert read_code(imgs[0]) < starts[-1] <= read_code(imgs[2])
    page = (contact / "miss.html").read_text()
    assert all(f'src="miss/{n}"' in page for n in names)
    assert all((contact / "miss" / n).is_file() for s in record["shots"] for n in s["thumbnails"])

    # the score strip: PySceneDetect's own adaptive_ratio, one value a frame, in the page and under the PNG sheet
    assert record["scores"]["file"] == "scores/miss.json"
    scores = json.loads((contact.parents[1] / "scenes" / "scores" / "miss.json").read_text())
    assert scores["key"] == record["key"]
    assert all(scores[k] == v for k, v in record["scores"].items() if k != "file")
    assert scores["metric"] == "adaptive_ratio (w=2)" and scores["threshold"] == 3.0
    assert len(scores["values"]) == sum(s.n_frames for s in MISS_TOUR)
    assert shot["try_threshold"] <= scores["values"][starts[-1]] < scores["threshold"]
    strip = Image.open(contact / "miss" / "scores.png")
    assert strip.size == (SHEET_W, STRIP_H)
    assert 'src="miss/scores.png"' in page
    sheet = Image.open(contact / "miss.png")
    assert sheet.width == SHEET_W and sheet.height > STRIP_H + 100

    # the hint names the time of the missed cut and a threshold to try, on the tile and in the list
    m = re.search(r"#(\d+): long shot \([^)]*\): a cut may be missed at ([\d.]+) s \(score ([\d.]+)\); "
                  r"try --threshold ([\d.]+) or --detector content", page)
    assert m, page
    assert int(m[1]) == shot["scene"] and abs(float(m[2]) - cut_s) <= 0.05 + 1e-9
    assert float(m[4]) == shot["try_threshold"] < float(m[3]) < 3.0
    assert page.count(html.escape(shot["hint"])) == 2  # on its tile and in the list at the top

    # rerun with that threshold (--force: the shots change, so the extracted frames do): the cut is found,
    # and the shot is no longer long
    scenes2, record2, _ = run(tmp_path, rendered, "--threshold", m[4], "--force")
    assert starts_at(scenes2, cut_s)
    assert all(starts_at(scenes2, first / FPS) for first in starts)
    assert not any(s["hint"] for s in record2["shots"])
    # so does the other suggestion
    scenes3, record3, _ = run(tmp_path, rendered, "--detector", "content", "--force")
    assert starts_at(scenes3, cut_s) and record3["scores"]["metric"] == "content_val"


def test_records_of_the_previous_format_are_recomputed(tmp_path, missed):
    rendered, _ = missed
    scenes, record, contact = run(tmp_path, rendered)
    data = contact.parents[1]
    added = ("thumbnails", "peak_s", "peak_score", "hint", "try_threshold")
    old = {k: v for k, v in record.items() if k != "scores"}
    old["shots"] = [{k: v for k, v in s.items() if k not in added} for s in record["shots"]]
    old["key"] = hashlib.sha256(json.dumps(record["params"], sort_keys=True).encode()).hexdigest()[:16]
    (data / "scenes" / "miss.json").write_text(json.dumps(old))  # as the previous detect_video wrote it
    images = sorted((data / "frames").rglob("*.jpg"))
    stamps = [p.stat().st_mtime_ns for p in images]
    scenes2, record2, _ = run(tmp_path, rendered)  # same options: no --force needed
    assert record2 == record and scenes2 == scenes
    assert images and [p.stat().st_mtime_ns for p in images] == stamps  # same shots: frames reused


def shots_of(lengths: list[float], peak: tuple[float, float] | None = (0.5, 1.83)) -> list[dict]:
    out, t = [], 0.0
    for n in lengths:
        out.append({"start_s": t, "end_s": t + n, "peak_s": t + peak[0] if peak else None,
                    "peak_score": peak[1] if peak else None})
        t += n
    return out


def test_missed_cut_hint_rule():
    # 3x the median: 10 s among 3 s shots is long, 9 s is not (not more than 3x)
    hints = missed_cut_hints(shots_of([3, 3, 10, 3]))
    assert [h is not None for h in hints] == [False, False, True, False]
    text, threshold = hints[2]
    assert text == ("long shot (10.0 s, 3.3x the median): a cut may be missed at 6.5 s (score 1.83); "
                    "try --threshold 1.7 or --detector content")
    assert threshold == 1.7
    assert missed_cut_hints(shots_of([3, 3, 9, 3]))[2] is None
    # the score less 0.05, rounded down to 0.1
    assert missed_cut_hints(shots_of([3, 3, 10], (1.0, 1.8)))[2][1] == 1.7
    assert missed_cut_hints(shots_of([3, 3, 10], (1.0, 2.62)))[2][1] == 2.5
    # past 20 s a shot is long whatever the others, even alone; one or two shots have no median rule
    assert missed_cut_hints(shots_of([25]))[0][0].startswith("long shot (25.0 s > 20 s): a cut may be missed")
    assert missed_cut_hints(shots_of([2, 15])) == [None, None]
    # ContentDetector: no --detector suggestion; no peak that could be a cut: no threshold
    assert missed_cut_hints(shots_of([3, 3, 10]), "content")[2][0].endswith("try --threshold 1.7")
    text, threshold = missed_cut_hints(shots_of([3, 3, 10], None))[2]
    assert threshold is None and text.endswith("no score peak inside it; try --detector content")
    assert missed_cut_hints([]) == []


def test_a_static_shot_gets_no_missed_cut_hint():
    # issue 31: a long shot rejected as static was told to "try --detector content"
    from kbr.curate.shots.decide import decide
    from kbr.curate.shots.detect import Thresholds

    shots = [{"scene": i, "start_s": 2.0 * i, "end_s": 2.0 * i + 2, "motion_px": 2.0, "zoom_ratio": 0.0,
              "zoom_r2": 0.0, "sharpness": [100.0] * 4, "peak_s": None, "peak_score": None} for i in range(4)]
    shots.append({**shots[0], "scene": 4, "start_s": 8.0, "end_s": 40.0})  # 16x the median: a hint
    long = [{**s, "motion_px": m} for s, m in zip([shots[-1]] * 2, (2.0, 0.0))]  # moving, then static
    for s in long:
        s["hint"], s["try_threshold"] = missed_cut_hints([*shots[:4], s])[-1]
    moving, static = (decide("v", [*shots[:4], s], Thresholds(), {})[-1] for s in long)
    assert moving["reject_reason"] is None and "--detector content" in moving["hint"]
    assert static["reject_reason"] == "static" and static["hint"] is None and static["try_threshold"] is None
