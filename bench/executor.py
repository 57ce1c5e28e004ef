"""Executor overhead on a small fixture set: `kbr curate all` with the local executor and with Ray, side by side.

Renders N short clips, serves them to yt-dlp on a loopback HTTP server and curates them from scratch
into a fresh root per run (download -> frames -> index), as a user would: one process per run, timed
wall-clock from start to exit. Ray starts (and stops) its own local instance with the same CPUs, so
the difference is Ray's start-up, scheduling and shutdown. Also times a bare ``ray.init`` +
``ray.shutdown``. Run: ``.venv/bin/python bench/executor.py [--videos 6] [--repeat 2]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from kbr.eval.synth.clips import render_video  # noqa: E402
from tests.helpers import Server, write_manifest  # noqa: E402

FAST = ["--trim-s", "2", "--keep", "10", "--every", "25", "--retries", "0", "--split-gap", "5"]


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    return dt


def bare_ray(cpus: int) -> float:
    code = (f"import ray; ray.init(address='local', num_cpus={cpus}, include_dashboard=False, log_to_driver=False); "
            "ray.shutdown()")
    return timed([sys.executable, "-c", code])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    cpus = min(2, os.cpu_count() or 1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "serve").mkdir()
        for i in range(args.videos):
            render_video(tmp / "serve" / f"c{i}.mp4", fps=30, duration_s=args.seconds, size=(320, 192), gop=60,
                         seed=i)
        server = Server(tmp / "serve")
        server.httpd.handle_error = lambda *a: None  # yt-dlp closing a probe connection early is not news
        manifest = write_manifest(tmp / "bench.csv", [
            {"video_id": f"c{i}", "url": server.url(f"c{i}.mp4"), "category": "natural"}
            for i in range(args.videos)])
        base = [sys.executable, "-m", "kbr.curate", "all", str(manifest), *FAST]
        runs = {"local --jobs 1": ["--jobs", "1"], f"local --jobs {cpus}": ["--jobs", str(cpus)],
                f"ray --ray-cpus {cpus}": ["--executor", "ray", "--ray-cpus", str(cpus)]}
        times: dict[str, list[float]] = {name: [] for name in runs}
        times["bare ray.init+shutdown"] = []
        n = 0
        for _ in range(args.repeat):  # interleaved, so machine noise hits every variant alike
            for name, extra in runs.items():
                n += 1
                times[name].append(timed([*base, "--root", str(tmp / f"root{n}"), *extra]))
            times["bare ray.init+shutdown"].append(bare_ray(cpus))
        server.close()
    best = {name: min(ts) for name, ts in times.items()}
    print(f"{args.videos} clips of {args.seconds:.0f} s (320x192, 30 FPS), {cpus} CPUs, best of {args.repeat}, "
          "each a fresh root (download + frames + index):")
    for name, t in best.items():
        print(f"  {name:<26} {t:6.2f} s")
    ray_name, local_name = f"ray --ray-cpus {cpus}", f"local --jobs {cpus}"
    print(f"ray / local --jobs {cpus} = {best[ray_name] / best[local_name]:.2f}")
    print(f"ray - local --jobs {cpus} = {best[ray_name] - best[local_name]:+.2f} s "
          f"(bare Ray start+stop {best['bare ray.init+shutdown']:.2f} s)")


if __name__ == "__main__":
    main()
