"""Loader samples/s per core on KITTI-sized 375x1242 PNGs beside SlowTV 720x1280 JPEGs, and what --transcode jpg buys.

    python bench/loader_png.py                  # kbr's loader (AR-Aug, KITTI at 192x640, SlowTV at 384x640)
    python bench/loader_png.py --frames 40 --batches 10 --config tiny

It writes a KITTI raw drive (PNG, the official layout, a calibration and a split file) and SlowTV-like JPEG
frames (bench/train_step.py's) into a temporary folder, imports the drive with ``kbr curate import kitti`` twice
(images in place, and ``--transcode jpg``), then measures on one core (``workers=0``, one torch thread):

1. decoding alone: one full-size image of each kind (what a sample pays three times: target and two supports);
2. the loader (``train.loader.build_loader`` over ``build_datasets``, as ``kbr train fit`` builds them): samples/s
   on the PNG drive, the transcoded drive and the SlowTV JPEGs;
3. the transcode itself: seconds per image at import (a one-time cost), and the bytes on disk.

Synthetic pixels (upscaled noise plus fine noise) stand in for photographs: PNG sizes and decode times depend
on content, so compare the printed PNG size with your own data's.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"
CALIB = """calib_time: 09-Jan-2012 13:57:47
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 \
0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
"""


def write_kitti(src: Path, n: int, size: tuple[int, int] = (1242, 375)) -> Path:
    """``src/<date>/<drive>/image_02/data/<frame:010>.png`` (n frames), the date's calibration; the splits folder."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(1)
    w, h = size
    base = np.asarray(Image.fromarray(rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)).resize(size))
    folder = src / DRIVE / "image_02" / "data"
    folder.mkdir(parents=True)
    for i in range(n):
        img = np.roll(base, 4 * i, axis=1) ^ rng.integers(0, 16, base.shape, dtype=np.uint8)
        Image.fromarray(img).save(folder / f"{i:010d}.png")
    (src / DRIVE.split("/")[0] / "calib_cam_to_cam.txt").write_text(CALIB)
    splits = src.parent / "splits"
    splits.mkdir()
    (splits / "train_files.txt").write_text("".join(f"{DRIVE} {i} l\n" for i in range(1, n - 1)))
    return splits


def decode_s(path: Path, reps: int = 5, draft: tuple[int, int] | None = None) -> float:
    """Seconds to open and fully decode `path` to RGB (median of `reps`)."""
    from PIL import Image

    times = []
    for _ in range(reps):
        t = time.perf_counter()
        with Image.open(path) as im:
            if draft:
                im.draft("RGB", draft)
            im.convert("RGB").load()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def loader_rate(cfg, data: Path, n_batches: int) -> float:
    """Samples/s of the training loader on `data` in this process (one core)."""
    from kbr.train.loader import build_datasets, build_loader

    bs = cfg.data.batch_size
    sets = build_datasets(cfg, [data])
    loader = build_loader(sets, [bs * (n_batches + 1)], bs, 0)
    it = iter(loader)
    next(it)  # first-batch set-up is not throughput
    t = time.perf_counter()
    for _ in range(n_batches):
        next(it)
    return n_batches * bs / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="kbr")
    ap.add_argument("--frames", type=int, default=60, help="frames of the KITTI drive and of the SlowTV clip")
    ap.add_argument("--batches", type=int, default=12, help="timed loader batches per dataset")
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    args = ap.parse_args()

    import torch
    from train_step import write_frames

    from kbr.curate.imports.kitti import import_kitti
    from kbr.train.config import load_config

    torch.set_num_threads(1)
    cfg = load_config(args.config, [*args.set, "model.depth.pretrained=false", "model.pose.pretrained=false",
                                    "data.workers=0"])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        splits = write_kitti(tmp / "kitti_raw", args.frames)
        slowtv = write_frames(tmp / "stv", n=args.frames)  # 1280x720 JPEG q95, dataset folder "bench"
        root = tmp / "data"
        t = time.perf_counter()
        import_kitti(tmp / "kitti_raw", splits, root, "kitti")
        check_s = (time.perf_counter() - t) / args.frames
        t = time.perf_counter()
        import_kitti(tmp / "kitti_raw", splits, root, "kitti_jpg", transcode="jpg", jpeg_quality=95)
        transcode_s = (time.perf_counter() - t) / args.frames
        png = next((tmp / "kitti_raw" / DRIVE / "image_02" / "data").glob("*.png"))
        jpg_k = next((root / "kitti_jpg" / "frames").rglob("*.jpg"))
        jpg_s = next((slowtv / "frames").rglob("*.jpg"))
        size_png = sum(p.stat().st_size for p in png.parent.glob("*.png")) / args.frames
        size_jpg = sum(p.stat().st_size for p in (root / "kitti_jpg" / "frames").rglob("*.jpg")) / args.frames

        d_png, d_jpg_k, d_jpg_s = decode_s(png), decode_s(jpg_k), decode_s(jpg_s)
        d_jpg_s_draft = decode_s(jpg_s, draft=(640, 360))
        rates = {name: loader_rate(cfg, path, args.batches) for name, path in
                 (("kitti png", root / "kitti"), ("kitti jpg", root / "kitti_jpg"), ("slowtv jpg", slowtv))}

    print(f"config {args.config}, batch {cfg.data.batch_size}, one core (workers 0, 1 torch thread), "
          f"{args.frames} frames per dataset, {args.batches} timed batches each")
    print(f"decode  KITTI 375x1242 PNG  {d_png * 1000:7.2f} ms/image  ({size_png / 1e6:.2f} MB)")
    print(f"decode  KITTI 375x1242 JPEG {d_jpg_k * 1000:7.2f} ms/image  ({size_jpg / 1e6:.2f} MB, --transcode jpg q95)")
    print(f"decode  SlowTV 720x1280 JPEG {d_jpg_s * 1000:6.2f} ms/image  full size; {d_jpg_s_draft * 1000:.2f} ms at "
          "1/2 DCT scale (data.jpeg_draft)")
    for name, rate in rates.items():
        print(f"loader  {name:<11} {rate:8.2f} samples/s per core  ({1000 / rate:.1f} ms/sample)")
    png_share = 3 * d_png * rates["kitti png"]
    print(f"PNG decoding: {png_share * 100:.0f} % of a KITTI PNG sample's loader time (3 decodes per sample)")
    print(f"--transcode jpg: x{rates['kitti jpg'] / rates['kitti png']:.2f} loader samples/s on KITTI; costs "
          f"{transcode_s * 1000:.1f} ms/image once at import (the plain import checks an image in "
          f"{check_s * 1000:.1f} ms) and {size_jpg / size_png * 100:.0f} % of the PNG bytes on disk")


if __name__ == "__main__":
    main()
