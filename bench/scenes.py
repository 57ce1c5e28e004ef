"""Shot-detection benchmark on a rendered 1280x720 tour, side by side in one run.

(a) our cut detection: AdaptiveDetector on the stream downscaled to ~320 px wide (`curate.shots.detect.find_cuts`);
(b) PySceneDetect's defaults at full resolution (AdaptiveDetector(), downscale 1);
(c) our whole shot stage (`detect_video`: cuts + motion/blur measurements + thumbnails).

Prints each as a multiple of real time (clip duration / wall time) and whether (a) and (b) found the
same cuts, and the true cuts. Run: ``.venv/bin/python bench/scenes.py [--seconds 60]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kbr.curate.shots.detect import DetectParams, ShotTask, detect_video, find_cuts
from kbr.eval.synth.clips import Shot, render_tour


def full_res_defaults(path: Path) -> list[tuple[float, float]]:
    from scenedetect import AdaptiveDetector, SceneManager, open_video

    video = open_video(str(path), backend="pyav")
    manager = SceneManager()
    manager.add_detector(AdaptiveDetector())
    manager.auto_downscale = False
    manager.downscale = 1
    manager.detect_scenes(video)
    return [(s.seconds, e.seconds) for s, e in manager.get_scene_list(start_in_scene=True)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--fps", type=int, default=30)
    args = ap.parse_args()
    kinds = ["pan", "static", "pan", "zoom", "pan", "blur", "pan", "pan"]
    n = int(args.seconds * args.fps) // len(kinds)
    shots = [Shot(k, n + (17 * i) % 40 - 20) for i, k in enumerate(kinds)]
    with tempfile.TemporaryDirectory() as tmp:
        clip = Path(tmp) / "tour.mp4"
        t = time.perf_counter()
        rendered, starts = render_tour(clip, shots, fps=args.fps, size=(1280, 720), gop=2 * args.fps)
        duration = rendered.duration_s
        print(f"clip: 1280x720 H.264 tour, {duration:.1f} s at {args.fps} FPS, {len(shots)} shots "
              f"(rendered in {time.perf_counter() - t:.0f} s)")
        truth = [s / args.fps for s in starts[1:]]
        t = time.perf_counter()
        ours, _ = find_cuts(clip, DetectParams())
        t_ours = time.perf_counter() - t
        t = time.perf_counter()
        default = full_res_defaults(clip)
        t_default = time.perf_counter() - t
        t = time.perf_counter()
        detect_video(ShotTask("tour", clip, Path(tmp) / "tour.json", Path(tmp) / "thumbs", DetectParams()))
        t_stage = time.perf_counter() - t
        cuts_ours, cuts_default = [s for s, _ in ours[1:]], [s for s, _ in default[1:]]
        frame = 1 / args.fps
        print(f"  (a) ours, adaptive @320 px      {t_ours:6.2f} s  = {duration / t_ours:5.1f}x real time")
        print(f"  (b) defaults, full resolution  {t_default:6.2f} s  = {duration / t_default:5.1f}x real time")
        print(f"  (c) ours, whole shot stage     {t_stage:6.2f} s  = {duration / t_stage:5.1f}x real time")
        print(f"  speed-up a vs b: {t_default / t_ours:.2f}x")
        same = len(cuts_ours) == len(cuts_default) and all(abs(a - b) <= frame for a, b in
                                                            zip(cuts_ours, cuts_default))
        print(f"  true cuts:  {[round(x, 3) for x in truth]}")
        print(f"  ours found {len(cuts_ours)}, defaults found {len(cuts_default)}; same cuts (within 1 frame): {same}")
        hits = sum(any(abs(c - x) <= frame for c in cuts_ours) for x in truth)
        print(f"  ours vs truth: {hits}/{len(truth)} cuts within one frame")


if __name__ == "__main__":
    main()
