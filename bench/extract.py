"""Frame-extraction benchmark: ours vs the KBR method vs the decode floor, side by side in one run.

(a) ours: `curate.frames.extract_video` (timestamp sampling, seeking past the 150 skipped frames of every
    250, JPEG q95 encoded on worker threads while decoding goes on), with FFmpeg's threads as kbr picks them
    for this machine (`curate.frames.frame_threads`); a_ft: the same with frame threads forced on;
(b) KBR's public code: ``ffmpeg -i clip -r 10 %06d.png`` writing every 10-FPS frame, then deleting
    150 of every 250;
(c) decode floor: PyAV decoding every frame of the clip with frame and slice threads (``thread_type="AUTO"``)
    and writing nothing; c1: the same with PyAV's default, slice threads only (on 2 cores the faster);
(d) the whole command: ``kbr curate all`` on a one-row manifest of the clip (``--trim-s 0``, a fresh root each
    time), as a user runs it: start-up, probing, checksum, frames, index and report.

The methods take turns, repetition by repetition, so a load on a shared machine weighs on all alike; each
figure is the median of the repetitions, with their spread (lowest-highest) beside it, and each ratio is the
median of the per-repetition ratios with its spread. Prints a/c, d/c (also as the ratio of the two methods'
fastest runs), d/c1, b/a and bytes per kept frame. Needs an ``ffmpeg`` binary for (b) (``apt-get install ffmpeg``).
Run: ``.venv/bin/python bench/extract.py [--duration 60] [--fps 30] [--reps 5]``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kbr.curate.frames import FrameParams, FrameTask, extract_video
from kbr.eval.synth.clips import render_video


def ours(clip: Path, work: Path, seek: bool = True, threads: int = 0) -> tuple[int, int]:
    out = work / f"ours-{seek}"
    shutil.rmtree(out, ignore_errors=True)
    params = FrameParams(trim_start_s="0", trim_end_s="0")
    res = extract_video(FrameTask("clip", clip, work, out, params, seek=seek, threads=threads))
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


def decode_floor(clip: Path, frame_threads: bool = True) -> tuple[int, int]:
    with av.open(str(clip)) as c:
        s = c.streams.video[0]
        if frame_threads:
            s.thread_type = "AUTO"
        n = sum(1 for _ in c.decode(s))
    return n, 0


def whole(clip: Path, work: Path) -> tuple[int, int]:
    """``kbr curate all`` on the clip in a subprocess, from a fresh root."""
    root = work / "whole"
    shutil.rmtree(root, ignore_errors=True)
    manifest = work / "slowtv_bench.csv"
    manifest.write_text(f"video_id,path,category\nclip,{clip},natural\n")
    exe = Path(sys.executable).with_name("kbr")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "kbr"]
    subprocess.run([*cmd, "curate", "all", str(manifest), "--root", str(root), "--trim-s", "0"], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    files = list((root / "slowtv_bench" / "frames").rglob("*.jpg"))
    return len(files), sum(p.stat().st_size for p in files)


def spread(xs: list[float], fmt: str = "{:.2f}") -> str:
    """The median of `xs` and its lowest-highest spread, as text."""
    return f"{fmt.format(statistics.median(xs))} ({fmt.format(min(xs))}-{fmt.format(max(xs))})"


def timed(fn, *args) -> tuple[float, tuple[int, int]]:
    t = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--gop", type=int, default=120, help="keyframe interval in frames (YouTube: 2-5 s)")
    ap.add_argument("--reps", type=int, default=5, help="runs per method, interleaved (medians are printed)")
    ap.add_argument("--methods", default="a,a_ft,a_noseek,b,c,c1,d", help="which of a, a_ft, a_noseek, b, c, c1, "
                    "d to run (c, the floor, always runs)")
    ap.add_argument("--clip", type=Path, help="render the clip here once and reuse it on later runs")
    args = ap.parse_args()
    chosen = set(args.methods.split(",")) | {"c"}
    ffmpeg = shutil.which("ffmpeg")
    if not ffmpeg and "b" in chosen:
        sys.exit("bench/extract.py needs an ffmpeg binary for the KBR baseline: apt-get install -y ffmpeg")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        clip = args.clip.resolve() if args.clip else work / "clip.mp4"
        t = time.perf_counter()
        if not clip.exists():  # (a kept --clip is not checked against --duration, --fps or --gop)
            render_video(clip, fps=args.fps, duration_s=args.duration, size=(1280, 720), gop=args.gop, seed=5)
        print(f"clip: 1280x720 H.264, {args.duration:.0f} s at {args.fps:g} FPS, GOP {args.gop}, "
              f"{clip.stat().st_size / 1e6:.1f} MB (rendered or found in {time.perf_counter() - t:.0f} s)")
        times: dict[str, list[float]] = {}
        info: dict[str, tuple[int, int]] = {}
        methods = {"a": (ours, clip, work), "a_ft": (ours, clip, work, True, 1 << 10),
                   "a_noseek": (ours, clip, work, False), "b": (kbr, clip, work, ffmpeg), "c": (decode_floor, clip),
                   "c1": (decode_floor, clip, False), "d": (whole, clip, work)}
        methods = {k: v for k, v in methods.items() if k in chosen}
        for _ in range(args.reps):
            for name, (fn, *fargs) in methods.items():
                dt, info[name] = timed(fn, *fargs)
                times.setdefault(name, []).append(dt)
        print(f"median of {args.reps} interleaved runs (lowest-highest); the machine may be shared:")
        for name, label in (("a", "ours (seek)"), ("a_ft", "ours (frame threads)"), ("a_noseek", "ours (no seek)"),
                            ("b", "KBR ffmpeg -r 10 + PNG"), ("c", "decode floor"),
                            ("c1", "decode floor (slice thr.)"), ("d", "kbr curate all (whole)")):
            if name not in times:
                continue
            n, size = info[name]
            per = f", {size / n / 1e3:.1f} kB per kept frame" if size else ""
            what = "frames decoded" if name in ("c", "c1") else "kept"
            print(f"  {label:<26} {spread(times[name])} s  ({n} {what}{per})")
        kept = {info[k][0] for k in ("a", "a_ft", "a_noseek", "b", "d") if k in info}
        assert len(kept) <= 1, f"methods kept different frame counts: {kept}"

        def ratio(x: str, y: str) -> str:
            return spread([p / q for p, q in zip(times[x], times[y])])

        if "a" in times:
            print(f"a/c = {ratio('a', 'c')}  (target <= 1.3)")
        if "d" in times:
            print(f"d/c = {ratio('d', 'c')}  (the whole command / the decode floor; target < 1.3)")
            print(f"d/c of the fastest runs = {min(times['d']) / min(times['c']):.2f}  (each method's quickest "
                  "run: what a load elsewhere on the machine added the least to)")
        if "d" in times and "c1" in times:
            print(f"d/c1 = {ratio('d', 'c1')}  (the whole command / the slice-threaded decode floor)")
        if "a_ft" in times and "a" in times:
            print(f"a_ft/a = {ratio('a_ft', 'a')}  (frame threads forced on / as kbr picks them here)")
        if "a" in times and "b" in times:
            print(f"b/a = {ratio('b', 'a')}  (target >= 5)")
        if "a_noseek" in times:
            print(f"a_noseek/c = {ratio('a_noseek', 'c')}")
        if "a" in info and "b" in info:
            print(f"bytes per kept frame: ours JPEG q95 {info['a'][1] / info['a'][0]:.0f}, "
                  f"KBR PNG {info['b'][1] / info['b'][0]:.0f}")

if __name__ == "__main__":
    main()
