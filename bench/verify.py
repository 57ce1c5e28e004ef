"""`kbr curate verify` benchmark: seconds per 10,000 stored images, full decode vs the stat-only reuse check.

(a) stat: what reuse checks today (`curate.frames.verify`: one ``os.stat`` per image);
(b) decode: `curate.verify.check_images` (Pillow decodes every image in full and checks its size), on 1 thread
    and on ``--jobs`` threads.

Images are JPEG q95 (the frames stage's default) at ``--size`` (SlowTV's 1280x720 by default), textured so that
they compress like video frames, written to a temporary folder that is dropped afterwards. Prints the seconds per
10,000 images of each and the ratios decode/stat and 1 thread/N threads. Run:
``.venv/bin/python bench/verify.py [--images 1000] [--size 1280x720] [--jobs 2] [--reps 2]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kbr.curate.verify import check_images


def write_images(folder: Path, n: int, width: int, height: int) -> pa.Table:
    """`n` JPEGs under ``folder/ds/frames/v/0000/``, and their frames-index rows (paths relative to `folder`)."""
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (height // 24 + 1, width // 24 + 1, 3), dtype=np.uint8)
    big = np.asarray(Image.fromarray(base).resize((width + 64, height), Image.BILINEAR))
    out = folder / "ds" / "frames" / "v" / "0000"
    out.mkdir(parents=True)
    rows = []
    for i in range(n):
        x = i % 64
        Image.fromarray(np.ascontiguousarray(big[:, x:x + width])).save(out / f"{i:07d}.jpg", quality=95)
        rows.append({"video_id": "v", "path": f"ds/frames/v/0000/{i:07d}.jpg", "width": width, "height": height})
    return pa.Table.from_pylist(rows)


def stat_all(root: Path, table: pa.Table) -> None:
    for rel in table.column("path").to_pylist():
        if os.stat(root / rel).st_size <= 0:
            raise AssertionError(rel)


def best(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    width, height = map(int, args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        table = write_images(root, args.images, width, height)
        mb = sum((root / p).stat().st_size for p in table.column("path").to_pylist()) / 1e6
        per = 10_000 / args.images
        t_stat = best(lambda: stat_all(root, table), args.reps) * per
        t_one = best(lambda: check_images(root, table, 1), args.reps) * per
        t_many = best(lambda: check_images(root, table, args.jobs), args.reps) * per
        assert not check_images(root, table, args.jobs)
    print(f"{args.images} JPEG q95 images at {width}x{height} ({mb / args.images * 1000:.0f} kB each), "
          f"best of {args.reps}, seconds per 10,000 images:")
    print(f"  {'stat only (reuse check)':<28}{t_stat:8.2f} s")
    print(f"  {'decode, 1 thread':<28}{t_one:8.2f} s")
    print(f"  {f'decode, {args.jobs} threads':<28}{t_many:8.2f} s")
    print(f"decode/stat: {t_many / t_stat:.0f}x;  1 thread / {args.jobs} threads: {t_one / t_many:.2f}x")


if __name__ == "__main__":
    main()
