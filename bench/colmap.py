"""Time the COLMAP intrinsics stage on a rendered room with a known camera.

Renders ``--frames`` frames (default 200, the stage's window length) at 640x360 with f = 500 px
(eval/synth/room.py), runs `curate.intrinsics.estimate.estimate_video` on them with the default parameters, and
prints the wall time split into rendering, database building (SIFT + sequential matching) and mapping, plus
the recovered intrinsics and their error against the truth.

    .venv/bin/python bench/colmap.py [--frames 200] [--size 640x360] [--focal 500] [--threads -1] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kbr.curate.intrinsics import colmap
from kbr.curate.intrinsics.estimate import IntrinsicsParams, IntrinsicsTask, estimate_video, read_frames
from kbr.eval.synth.room import render_room


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--focal", type=float, default=500.0)
    ap.add_argument("--threads", type=int, default=-1)
    ap.add_argument("--keep", type=Path, default=None, help="render here and keep it (default: a temp dir)")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    root = args.keep or Path(tempfile.mkdtemp(prefix="kbr-bench-colmap-"))
    try:
        t0 = time.perf_counter()
        seq = render_room(root, n_frames=args.frames, size=(w, h), f=args.focal)
        t_render = time.perf_counter() - t0
        rows, fw, fh = read_frames(seq.root, seq.dataset, seq.video_id)
        params = replace(IntrinsicsParams(), n_frames=args.frames)
        task = IntrinsicsTask(seq.video_id, seq.root, seq.dataset, rows, fw, fh, None, params, threads=args.threads,
                              force=True)
        t0 = time.perf_counter()
        r = estimate_video(task)
        t_est = time.perf_counter() - t0
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    mapping = sum(a.get("runtime_s", 0.0) for a in r["attempts"] if "focal_prior_px" in a)
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, pycolmap {colmap.available()} on {r['device']}")
    print(f"frames: {args.frames} at {w}x{h}, true f = {args.focal:g} px, cx = {w / 2:g}, cy = {h / 2:g}")
    print(f"render: {t_render:.1f} s")
    print(f"estimate_video: {t_est:.1f} s total, {len(r['attempts'])} attempt(s), mapping {mapping:.1f} s, "
          f"features + matching + window choice {t_est - mapping:.1f} s")
    print(f"status: {r['status']}  k_source: {r['k_source']}  model: {r['camera_model']}  "
          f"registered: {r['n_registered']}/{r['n_images']}  seed: {r['seed']}  prior: {r['focal_prior']}")
    if r["fx"] is not None:
        print(f"fx = {r['fx']:.2f} ({100 * (r['fx'] / args.focal - 1):+.2f} %), fy = {r['fy']:.2f}, "
              f"cx = {r['cx']:.2f}, cy = {r['cy']:.2f}, k1 = {r['k1']:+.5f}, "
              f"mean reprojection error {r['mean_reproj_error']:.3f} px")
    else:
        print(f"error: {r['error']}")


if __name__ == "__main__":
    main()
