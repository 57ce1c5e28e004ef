"""CribsTV shots: cut detection with PySceneDetect, per-shot motion/blur measurements, and the verdicts.

The worker (`detect_video`) is the expensive part and depends only on the video and the detector
settings: it finds the cuts (``open_video`` + ``SceneManager``, AdaptiveDetector by default, on a stream
downscaled to about `detect_width` pixels), then samples a few pairs of frames 0.1 s apart inside
every shot and stores, per shot, the optical-flow motion, how much of it a zoom about the centre
explains, and the sharpness. The verdict (`verdict`) is a pure function of those numbers and the
thresholds, so changing a threshold never re-decodes a video.

Measurements are taken on grey frames resized to `ANALYSIS_WIDTH` pixels wide, so thresholds do not
depend on the source resolution:

- ``motion_px``: median displacement of corners tracked by Lucas-Kanade optical flow between frames
  0.1 s apart, in pixels at that width (median over the sampled pairs);
- ``zoom_ratio``: how much of the motion a scale about the image centre explains, from a RANSAC
  similarity fit to the tracks (see `flow_stats`; median over pairs); ``zoom_r2`` is that fit's inlier
  share (a real zoom is an exact similarity; walking forward through a room is not, parallax);
- ``sharpness``: the variance of the Laplacian of each sampled frame (a list; `verdict` calls a shot
  ``blur`` when most of them are low).

For review (`curate.shots.contact`) the worker also keeps what a missed cut would show:

- ``thumbnails``: the first, middle and last sampled frame of each shot (``thumbnail`` is the first, the
  one ``scenes.parquet`` names); a shot whose first and last frames show different rooms hides a cut;
- ``scores``: the detector's own per-frame score, read from PySceneDetect's `StatsManager`
  (``adaptive_ratio (w=2)`` for AdaptiveDetector, ``content_val`` for ContentDetector; a cut is where it
  reaches ``threshold``). The record holds ``metric``, ``threshold``, ``fps`` and ``file``; the series is
  beside it, in ``scenes/scores/<video_id>.json`` (compact JSON: the record's ``key``, the same fields and
  ``values``, one a frame, rounded to 0.01: frame i at i / fps, the average rate; null at the first and
  last frames, where the detector computes none), and is drawn as the score strip
  ``report/contact/<video_id>/scores.png`` with the threshold and the cuts;
- ``peak_s``, ``peak_score``: the highest score inside a shot at a frame that could become a cut (at least
  ``min_scene_len_frames`` from both ends of the shot and, for adaptive, with ``content_val`` at least the
  detector's ``min_content_val``, 15), or None.

A shot is *long* (`missed_cut_hints`) when it lasts more than `LONG_SHOT_FACTOR` (3) times the median shot
of its video (videos of 3 shots or more), or more than `LONG_SHOT_S` (20 s) whatever the others. A long
shot gets a ``hint``: "a cut may be missed at <peak_s> s (score <peak_score>); try --threshold <T>", where
T is the peak score less 0.05, rounded down to 0.1 (score 1.83 -> 1.7), so that a rerun with it cuts there;
AdaptiveDetector's hints add "or --detector content" (between textures of similar statistics, where
AdaptiveDetector's ratio stays low, ContentDetector's fixed threshold found the cuts). ``try_threshold``
holds T. Hints never change a verdict.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING

from kbr.curate.sampling import Tick, shot_ticks
from kbr.curate.status import RERUN, StageResult
from kbr.curate.util import atomic_write_bytes, atomic_write_json, read_json

if TYPE_CHECKING:  # (numpy is imported where it is used: `kbr curate --help` goes without it)
    import numpy as np

ANALYSIS_WIDTH = 320
REASONS = ("short", "static", "blur", "zoom", "manual")
RECORD_FORMAT = 2  # what `detect_video` writes; in every key, so a new format recomputes old records
LONG_SHOT_FACTOR = 3.0  # a shot longer than this many times its video's median shot is long (a hint only)
LONG_SHOT_S = 20.0  # and so is any shot longer than this, in seconds
THUMB_ROLES = ("", "_mid", "_last")  # file name suffixes of a shot's first, middle and last sampled frame
SCORES_DIR = "scores"  # the per-frame scores of scenes/<video_id>.json are in scenes/scores/<video_id>.json


DETECTORS = ("adaptive", "content")  # PySceneDetect detectors we drive


@dataclass(frozen=True)
class DetectParams:
    """What changes the detected shots or their measurements; a change re-runs detection."""

    detector: str = "adaptive"  # one of DETECTORS
    threshold: float | None = None  # the detector's own default when None (adaptive 3.0, content 27.0)
    min_scene_len_frames: int = 8  # cuts closer than this are merged by the detector; `short` is ours
    detect_width: int = 320  # decode is full size, detection runs on frames downscaled to about this
    pairs_per_shot: int = 8
    margin_s: float = 0.1
    source_sha256: str = ""

    def key(self) -> str:
        """Short hex fingerprint of every field and of `RECORD_FORMAT`."""
        fields = {**asdict(self), "record_format": RECORD_FORMAT}
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Thresholds:
    """Shot filter thresholds. Defaults chosen on the fixture shots of eval/synth/clips.py (see README)."""

    min_shot_s: float = 1.0  # the paper's setting
    static_px: float = 0.3  # median track motion per 0.1 s at 320 px wide; fixture: static 0.0, others >= 1.3
    zoom_ratio: float = 0.6  # fixture: zoom 0.97, pans <= 0.01
    zoom_r2: float = 0.7  # RANSAC inlier share; fixture: 0.86-0.92
    blur_var: float = 20.0  # tile-median Laplacian variance at 320 px wide; fixture: blurred 9-10, sharp >= 35
    blur_frac: float = 0.6  # share of sampled frames below blur_var that makes a shot `blur`


@dataclass(frozen=True)
class ShotTask:
    """One video's shot-detection job."""

    video_id: str
    source: Path
    out: Path  # <root>/<dataset>/scenes/<video_id>.json
    thumbs: Path  # <root>/<dataset>/report/contact/<video_id>/
    params: DetectParams
    log: Path | None = None  # the run's log file: PySceneDetect's warnings (`curate.runlog`)
    verbose: bool = False  # -v: the libraries' messages (FFmpeg's too) on stderr as well


@dataclass(frozen=True)
class Detection:
    """What PySceneDetect found in one video: the shots, the duration and the per-frame scores."""

    shots: list[tuple[float, float]]  # (start_s, end_s)
    duration_s: float
    metric: str  # the StatsManager key of the score the detector compares with `threshold`
    threshold: float  # the threshold in effect (the detector's default when DetectParams.threshold is None)
    fps: float  # the average frame rate: frame i of `scores` is at i / fps
    scores: list[float | None] = field(default_factory=list)  # per frame, rounded; None where there is none
    peaks: list[tuple[float, float] | None] = field(default_factory=list)  # per shot: (time_s, score) or None


def detect_cuts(path: Path, p: DetectParams) -> Detection:
    """Run PySceneDetect on `path` with a `StatsManager`, so the per-frame scores come back with the cuts."""
    from scenedetect import AdaptiveDetector, ContentDetector, SceneManager, StatsManager, open_video

    video = open_video(str(path), backend="pyav", suppress_output=True)  # FFmpeg's printing: `curate.runlog`
    if p.detector not in DETECTORS:
        raise ValueError(f"unknown detector {p.detector!r} (adaptive or content)")
    cls, arg = (AdaptiveDetector, "adaptive_threshold") if p.detector == "adaptive" else (ContentDetector, "threshold")
    threshold = p.threshold if p.threshold is not None else float(inspect.signature(cls).parameters[arg].default)
    detector = cls(min_scene_len=p.min_scene_len_frames, **{arg: threshold})
    if p.detector == "adaptive":  # "adaptive_ratio (w=2)": the one metric it adds to ContentDetector's
        metric = next(k for k in detector.get_metrics() if k not in ContentDetector.METRIC_KEYS)
    else:
        metric = ContentDetector.FRAME_SCORE_KEY  # "content_val"
    stats = StatsManager()
    manager = SceneManager(stats_manager=stats)
    manager.add_detector(detector)
    manager.auto_downscale = False
    manager.downscale = max(1, round(video.frame_size[0] / p.detect_width))
    manager.detect_scenes(video)
    scenes = manager.get_scene_list(start_in_scene=True)
    # a cut at frame f is what the detector said about f; content_val gates adaptive cuts (min_content_val)
    rows = [stats.get_metrics(i, [metric, ContentDetector.FRAME_SCORE_KEY]) for i in range(video.frame_number)]
    min_content = detector.min_content_val if p.detector == "adaptive" else 0.0
    fps = float(video.frame_rate)
    peaks = []
    for start, end in scenes:
        lo, hi = start.frame_num + p.min_scene_len_frames, min(end.frame_num - p.min_scene_len_frames, len(rows) - 1)
        cand = [(rows[f][0], f) for f in range(lo, hi + 1)
                if rows[f][0] is not None and (rows[f][1] or 0.0) >= min_content]
        best = max(cand, default=None)
        peaks.append(None if best is None else (round(best[1] / fps, 3), round(float(best[0]), 3)))
    return Detection(shots=[(s.seconds, e.seconds) for s, e in scenes], duration_s=video.duration.seconds,
                     metric=metric, threshold=float(threshold), fps=fps,
                     scores=[None if v is None else round(float(v), 2) for v, _ in rows], peaks=peaks)


def find_cuts(path: Path, p: DetectParams) -> tuple[list[tuple[float, float]], float]:
    """Shots as (start_s, end_s) from PySceneDetect, plus the video duration in seconds."""
    found = detect_cuts(path, p)
    return found.shots, found.duration_s


def missed_cut_hints(shots: list[dict], detector: str = "adaptive") -> list[tuple[str, float | None] | None]:
    """Per shot: None, or (hint, threshold to try) for a long shot; the rule is in the module docstring.

    Args:
        shots: shot records with ``start_s``, ``end_s``, ``peak_s`` and ``peak_score``.
        detector: the detector that found them (adaptive also suggests ``--detector content``).
    """
    import numpy as np

    lengths = [s["end_s"] - s["start_s"] for s in shots]
    median = float(np.median(lengths)) if lengths else 0.0
    alt = " or --detector content" if detector == "adaptive" else ""
    out = []
    for s, n in zip(shots, lengths):
        by_median = len(shots) >= 3 and median > 0 and n > LONG_SHOT_FACTOR * median
        if not (by_median or n > LONG_SHOT_S):
            out.append(None)
            continue
        why = f"long shot ({n:.1f} s, {n / median:.1f}x the median)" if by_median else \
            f"long shot ({n:.1f} s > {LONG_SHOT_S:g} s)"
        score = s.get("peak_score")
        suggest = math.floor((score - 0.05) * 10) / 10 if score is not None else None  # at least 0.05 below
        if suggest is None or suggest <= 0:
            out.append((f"{why}: no score peak inside it{'; try --detector content' if alt else ''}", None))
            continue
        out.append((f"{why}: a cut may be missed at {s['peak_s']:.1f} s (score {score:.2f}); "
                    f"try --threshold {suggest:g}{alt}", suggest))
    return out


def analysis_blocks(shots: list[tuple[float, float]], p: DetectParams) -> list[list[Tick]]:
    """Pairs of 10-FPS ticks 0.1 s apart, evenly spread over each shot; `segment` is the shot number."""
    blocks = []
    for scene, (start, end) in enumerate(shots):
        ks = shot_ticks(start, end, p.margin_s)
        if len(ks) < 2:
            continue
        n = min(p.pairs_per_shot, len(ks) - 1)
        firsts = sorted({ks[0] + round(j * (len(ks) - 2) / max(1, n - 1)) for j in range(n)})
        for k in firsts:
            # i marks the role in the pair: 0 first, 1 second
            blocks.append([Tick(k, Fraction(k, 10), 0, scene), Tick(k + 1, Fraction(k + 1, 10), 1, scene)])
    return blocks


def flow_stats(g0: np.ndarray, g1: np.ndarray) -> tuple[float, float, float] | None:
    """(median motion px, zoom share, inlier share) between two (H, W) uint8 frames 0.1 s apart.

    None when fewer than 8 corners can be tracked (a blank wall, a defocused frame).

    Corners of `g0` are tracked into `g1` with pyramidal Lucas-Kanade optical flow, and a similarity
    (scale, rotation, translation) is fitted to the tracks with RANSAC (`cv2.estimateAffinePartial2D`),
    so small regions that move on their own (people, overlays) do not sway it. The zoom share compares
    the displacement the scale causes at the mean track radius with the translation of the image
    centre: about 1 for a zoom about the centre, about 0 for a pan.
    """
    import cv2
    import numpy as np

    pts = cv2.goodFeaturesToTrack(g0, maxCorners=400, qualityLevel=0.01, minDistance=6)
    if pts is None or len(pts) < 8:
        return None
    nxt, ok, _ = cv2.calcOpticalFlowPyrLK(g0, g1, pts, None, winSize=(21, 21), maxLevel=3)
    ok = ok.ravel() == 1
    p0, p1 = pts.reshape(-1, 2)[ok], nxt.reshape(-1, 2)[ok]
    if len(p0) < 8:
        return None
    motion = float(np.median(np.linalg.norm(p1 - p0, axis=1)))
    M, inliers = cv2.estimateAffinePartial2D(p0, p1, method=cv2.RANSAC, ransacReprojThreshold=1.0)
    if M is None:
        return motion, 0.0, 0.0
    h, w = g0.shape
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    scale = float(np.sqrt(abs(np.linalg.det(M[:, :2]))))
    radius = float(np.mean(np.linalg.norm(p0 - centre, axis=1)))
    zoom_px = abs(scale - 1.0) * radius
    shift_px = float(np.linalg.norm(M[:, :2] @ centre + M[:, 2] - centre))
    share = zoom_px / (zoom_px + shift_px) if zoom_px + shift_px > 1e-6 else 0.0
    return motion, share, float(inliers.mean())


def sharpness(g: np.ndarray, tiles: int = 4) -> float:
    """Median over a tiles x tiles grid of the variance of the Laplacian of an (H, W) uint8 frame.

    Low means blurred. The median over tiles keeps a small sharp overlay (a logo, a caption) from
    making a defocused frame look sharp.
    """
    import cv2
    import numpy as np

    lap = cv2.Laplacian(g, cv2.CV_64F)
    h, w = lap.shape
    return float(np.median([lap[i * h // tiles : (i + 1) * h // tiles, j * w // tiles : (j + 1) * w // tiles].var()
                            for i in range(tiles) for j in range(tiles)]))


def _grey(frame) -> np.ndarray:
    h = max(2, round(frame.height * ANALYSIS_WIDTH / frame.width / 2) * 2)
    return frame.reformat(width=ANALYSIS_WIDTH, height=h, format="gray").to_ndarray()


def thumb_frames(blocks: list[list[Tick]]) -> dict[tuple[int, int], list[int]]:
    """(shot, grid frame) -> roles (0 first, 1 middle, 2 last) among each shot's sampled frames."""
    by_shot: dict[int, set[int]] = {}
    for block in blocks:
        for tick in block:
            by_shot.setdefault(tick.segment, set()).add(tick.frame)
    picks: dict[tuple[int, int], list[int]] = {}
    for shot, frames in by_shot.items():
        ks = sorted(frames)
        for role, k in enumerate((ks[0], ks[len(ks) // 2], ks[-1])):
            picks.setdefault((shot, k), []).append(role)
    return picks


def measure(path: Path, shots: list[tuple[float, float]], p: DetectParams, thumbs: Path) -> list[dict]:
    """Per-shot measurements over the sampled pairs; writes the first, middle and last sample of each shot.

    The first is ``scene_<n>.jpg`` (``thumbnail``), the others ``scene_<n>_mid.jpg`` and ``scene_<n>_last.jpg``
    (``thumbnails`` lists all three, in that order).
    """
    from kbr.curate.video import sample_displayed

    per = [{"motion": [], "zoom": [], "r2": [], "sharp": [], "thumbnails": [None] * len(THUMB_ROLES)} for _ in shots]
    thumbs.mkdir(parents=True, exist_ok=True)
    blocks = analysis_blocks(shots, p)
    picks = thumb_frames(blocks)
    first = None
    for tick, _t, frame in sample_displayed(path, blocks, min_seek_gap_s=5.0):
        g = _grey(frame)
        m = per[tick.segment]
        for role in picks.pop((tick.segment, tick.frame), []):
            thumb = thumbs / f"scene_{tick.segment:04d}{THUMB_ROLES[role]}.jpg"
            frame.to_image().resize((ANALYSIS_WIDTH, g.shape[0])).save(thumb, quality=85)
            m["thumbnails"][role] = thumb.name
        if tick.i == 0:
            first = g
            m["sharp"].append(sharpness(g))
        elif (stats := flow_stats(first, g)) is not None:
            m["motion"].append(stats[0])
            m["zoom"].append(stats[1])
            m["r2"].append(stats[2])
    return per


def detect_video(task: ShotTask) -> StageResult:
    """Detect and measure one video's shots; writes `task.out`; returns a status value, never raises.

    Also draws the score strip ``task.thumbs / "scores.png"`` for the contact sheet.
    """
    from kbr.curate.runlog import library_log
    from kbr.curate.shots.contact import write_strip
    from kbr.curate.video import VideoError

    key = task.params.key()
    done = read_json(task.out)
    if done and done.get("key") == key and done["status"] not in ("shot_error", *RERUN):  # unexplained: retried
        return {"video_id": task.video_id, "status": done["status"], "error": done["error"], "cached": True}
    result = {"video_id": task.video_id, "status": "ok", "error": None, "key": key, "params": asdict(task.params)}
    try:
        with library_log(task.log, task.verbose):
            found = detect_cuts(task.source, task.params)
        per = measure(task.source, found.shots, task.params, task.thumbs)
        result["duration_s"] = found.duration_s
        shots = [
            {"scene": i, "start_s": s, "end_s": e, "thumbnail": m["thumbnails"][0], "thumbnails": m["thumbnails"],
             "motion_px": _median(m["motion"]), "zoom_ratio": _median(m["zoom"]), "zoom_r2": _median(m["r2"]),
             "sharpness": [round(x, 3) for x in m["sharp"]],
             "peak_s": peak[0] if peak else None, "peak_score": peak[1] if peak else None}
            for i, ((s, e), m, peak) in enumerate(zip(found.shots, per, found.peaks))]
        for shot, hint in zip(shots, missed_cut_hints(shots, task.params.detector)):
            shot["hint"], shot["try_threshold"] = hint or (None, None)
        result["shots"] = shots
        scores = {"metric": found.metric, "threshold": found.threshold, "fps": found.fps}
        # the series beside the record, compact, so that reading the records (every run does) stays cheap
        atomic_write_bytes(task.out.parent / SCORES_DIR / task.out.name,
                           json.dumps({"key": key, **scores, "values": found.scores}, separators=(",", ":")).encode())
        result["scores"] = {**scores, "file": f"{SCORES_DIR}/{task.out.name}"}
        write_strip(task.thumbs / "scores.png", {**scores, "values": found.scores}, shots, found.duration_s)
    except (VideoError, ValueError) as e:
        result.update(status="corrupt", error=str(e), shots=[])
    except Exception as e:  # scenedetect/OpenCV/OS failures: this video's problem, but maybe not for ever
        result.update(status="shot_error", error=f"{type(e).__name__}: {e}"[:500], shots=[])
    atomic_write_json(task.out, result)
    return {"video_id": task.video_id, "status": result["status"], "error": result["error"], "cached": False}


def _median(xs: list[float]) -> float | None:
    import numpy as np

    return float(np.median(xs)) if xs else None


def verdict(shot: dict, t: Thresholds) -> str | None:
    """Why a shot is rejected (``short``, ``blur``, ``static``, ``zoom``) or None to keep it.

    Checked in that order: blur first because motion cannot be measured on defocused frames; a shot
    where no corner could be tracked at all (``motion_px`` None) counts as static.
    """
    if shot["end_s"] - shot["start_s"] < t.min_shot_s:
        return "short"
    sharp = shot["sharpness"]
    if sharp and sum(v < t.blur_var for v in sharp) >= t.blur_frac * len(sharp):
        return "blur"
    if shot["motion_px"] is None or shot["motion_px"] < t.static_px:
        return "static"
    if shot["zoom_ratio"] >= t.zoom_ratio and shot["zoom_r2"] >= t.zoom_r2:
        return "zoom"
    return None
