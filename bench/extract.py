"""Frame-extraction benchmark: ours vs the KBR method vs the decode floor, side by side in one run.

(a) ours: `curate.frames.extract_video` (timestamp sampling, seeking past the 150 skipped frames of every
    250, JPEG q95 encoded on worker threads while decoding goes on);
(b) KBR's public code: ``ffmpeg -i clip -r 10 %06d.png`` writing every 10-FPS frame, then deleting
    150 of every 250;
(c) decode floor: PyAV decoding every frame of the clip and writing nothing.

Prints a/c, b/a and bytes per kept frame. Needs an ``ffmpeg`` binary for (b) (``apt-get install ffmpeg``).
Run: ``.venv/bin/python bench/extract.py [--duration 60] [--fps 30] [--reps 2]``.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kbr.curate.frames import FrameParams, FrameTask, extract_video
from kbr.eval.synth.clips import render_video


def ours(clip: Path, work: Path, seek: bool = True) -> tuple[int, int]:
    out = work / f"ours-{seek}"
    shutil.rmtree(out, ignore_errors=True)
    params = FrameParams(trim_start_s="0", trim_end_s="0")
    res = extract_video(FrameTask("clip", clip, work, out, params, seek=seek))
    files = list(out.rglob("*.jpg"))
    return res["n_frames"], sum(p.stat().st_size for p in files)


def kbr(clip: Path, work: Path, ffmpeg: str) -> tuple[int, int]:
    out = work / "kbr"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    subprocess.run([ffmpeg, "-loglevel", "error", "-i", str(clip), "-r", "10", str(out / "%06d.png")], check=True)
    files = sorted(out.glob("*.png"))
    for i, p in enumerate(files):
        if i % 250 >= 100:
            p.unlink()
    kept = sorted(out.glob("*.png"))
    return len(kept), sum(p.stat().st_size for p in kept)


def decode_floor(clip: Path) -> tuple[int, int]:
    with av.open(str(clip)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        n = sum(1 for _ in c.decode(s))
    return n, 0


def timed(fn, *args) -> tuple[float, tuple[int, int]]:
    t = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--gop", type=int, default=120, help="keyframe interval in frames (YouTube: 2-5 s)")
    ap.add_argument("--reps", type=int, default=2, help="best of this many runs per method, interleaved")
    args = ap.parse_args()
    ffmpeg = shutil.which("ffmpeg")
    if not ffmpeg:
        sys.exit("bench/extract.py needs an ffmpeg binary for the KBR baseline: apt-get install -y ffmpeg")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        clip = work / "clip.mp4"
        t = time.perf_counter()
        render_video(clip, fps=args.fps, duration_s=args.duration, size=(1280, 720), gop=args.gop, seed=5)
        print(f"clip: 1280x720 H.264, {args.duration:.0f} s at {args.fps:g} FPS, GOP {args.gop}, "
              f"{clip.stat().st_size / 1e6:.1f} MB (rendered in {time.perf_counter() - t:.0f} s)")
        best: dict[str, float] = {}
        info: dict[str, tuple[int, int]] = {}
        methods = {"a": (ours, clip, work), "a_noseek": (ours, clip, work, False), "b": (kbr, clip, work, ffmpeg),
                   "c": (decode_floor, clip)}
        for _ in range(args.reps):
            for name, (fn, *fargs) in methods.items():
                dt, info[name] = timed(fn, *fargs)
                best[name] = min(best.get(name, float("inf")), dt)
        for name, label in (("a", "ours (seek)"), ("a_noseek", "ours (no seek)"), ("b", "KBR ffmpeg -r 10 + PNG"),
                            ("c", "decode floor")):
            n, size = info[name]
            per = f", {size / n / 1e3:.1f} kB per kept frame" if size else ""
            print(f"  {label:<24} {best[name]:7.2f} s  ({n} {'frames decoded' if name == 'c' else 'kept'}{per})")
        assert info["a"][0] == info["b"][0] == info["a_noseek"][0], "methods kept different frame counts"
        print(f"a/c = {best['a'] / best['c']:.2f}  (target <= 1.3)")
        print(f"b/a = {best['b'] / best['a']:.2f}  (target >= 5)")
        print(f"a_noseek/c = {best['a_noseek'] / best['c']:.2f}")
        print(f"bytes per kept frame: ours JPEG q95 {info['a'][1] / info['a'][0]:.0f}, "
              f"KBR PNG {info['b'][1] / info['b'][0]:.0f}")


if __name__ == "__main__":
    main()
