"""Data-loader throughput vs training throughput, side by side in one run.

    python bench/train_step.py --config tiny            # CPU, the config's default worker count
    python bench/train_step.py --config kbr --steps 2   # 384x640, ConvNeXt-B + ConvNeXt-T
    python bench/train_step.py --config kbr --device cuda --hw 384x640 --amp none   # fp32 (TF32): step time,
                                                        # peak memory, MFU; --amp bf16 for bf16 autocast
    python bench/train_step.py --config kbr --set model.depth.encoder=resnet10t --set model.pose.encoder=resnet10t
                                                        # kbr's loader (384x640 reference) on a small CPU

It writes SlowTV-like 1280x720 JPEG frames and a ``frames.parquet`` into a temporary folder, then measures
(1) the loader alone (decode, AR-Aug crop of the stored frame, resize, augment, collate with the config's
workers) on the same batches three ways: full-size JPEG decoding with the photometric augmentations in the
workers (the loader before issue 15), reduced-scale DCT decoding (Pillow ``Image.draft``), and reduced-scale
decoding with the photometric augmentations deferred to the training device (``aug.photometric_on=device``,
what ``auto`` does on CUDA), with the per-batch cost of applying them there; (2) training steps alone on a
batch already in memory (forward, backward, AdamW); (3) the share of a training loop's time spent waiting for
the loader. The loader is not the bottleneck when the ratio loader/train is above 1.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def write_frames(root: Path, n: int = 60, size: tuple[int, int] = (1280, 720)) -> Path:
    import numpy as np
    import pyarrow as pa
    from PIL import Image

    from kbr.curate.index import FRAMES, write_table

    rng = np.random.default_rng(0)
    w, h = size
    base = np.asarray(Image.fromarray(rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8)).resize(size))
    rows = []
    for i in range(n):
        rel = f"bench/frames/v0/0000/{i:07d}.jpg"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        img = np.roll(base, 4 * i, axis=1) ^ rng.integers(0, 16, base.shape, dtype=np.uint8)
        Image.fromarray(img).save(root / rel, quality=95)
        rows.append({"dataset": "bench", "video_id": "v0", "category": "natural", "subcategory": "", "segment": 0,
                     "frame": i, "time_s": i / 10, "path": rel, "width": w, "height": h, "split": "train",
                     "fx": None, "fy": None, "cx": None, "cy": None})
    write_table(pa.Table.from_pylist(rows, schema=FRAMES), root / "bench" / "index" / "frames.parquet")
    return root / "bench"


def data_wait(cfg, data: Path, bs: int, workers: int, dev, model, opt, steps: int) -> float:
    """The share of wall time a training loop spends waiting for the loader (photometric on the device)."""
    import torch

    from kbr.train.augment import apply_batch
    from kbr.train.loader import build_datasets, build_loader

    sets = build_datasets(cfg, [data], defer_photometric=True)
    loader = build_loader(sets, [bs * (steps + 1)], bs, workers)
    it = iter(loader)
    wait = total = 0.0
    for i in range(steps + 1):
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        batch = apply_batch({k: v.to(dev) if isinstance(v, torch.Tensor) else v for k, v in batch.items()})
        loss, _ = model(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i:  # the first batch waits for worker start-up
            wait, total = wait + t1 - t0, total + time.perf_counter() - t0
    return wait / total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--steps", type=int, default=None, help="timed training steps (default: 10 tiny, 2 others)")
    ap.add_argument("--batches", type=int, default=None, help="timed loader batches (default: 3x workers + 4)")
    ap.add_argument("--workers", type=int, default=None, help="loader workers (default: the config's)")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    ap.add_argument("--amp", default="bf16", choices=("bf16", "none"), help="CUDA: bf16 autocast or fp32 (TF32 "
                    "matmuls as train.matmul)")
    ap.add_argument("--hw", default=None, help="train steps at this HxW, e.g. 384x640 (default: the loader's size)")
    ap.add_argument("--wait-steps", type=int, default=6, help="steps of the loader+training loop that measures "
                    "the data-wait share (0: skip)")
    ap.add_argument("--peak-tflops", type=float, default=989.0, help="accelerator peak for MFU (H100 bf16 dense)")
    args = ap.parse_args()

    import torch

    from kbr.train.augment import apply_batch
    from kbr.train.config import load_config
    from kbr.train.loader import build_datasets, build_loader
    from kbr.train.objective import KBRModel

    sets_ = [*args.set, "model.depth.pretrained=false", "model.pose.pretrained=false"]  # no hub here
    if args.batch_size:
        sets_.append(f"data.batch_size={args.batch_size}")
    cfg = load_config(args.config, sets_)
    workers = cfg.data.workers if args.workers is None else args.workers
    bs = cfg.data.batch_size
    steps = args.steps or (10 if args.config == "tiny" else 2)
    n_batches = args.batches or 3 * max(workers, 1) + 4
    tmp = tempfile.TemporaryDirectory()  # the frames stay until the end: the data-wait loop reads them too
    data = write_frames(Path(tmp.name))
    n_per = bs * (n_batches + 2 * max(workers, 1) + 2)
    cfg = cfg.replace("data", n_per_epoch={"default": n_per})

    def loader_rate(draft: bool, defer: bool) -> tuple[float, dict]:
        sets = build_datasets(cfg.replace("data", jpeg_draft=draft), [data], defer_photometric=defer)
        loader = build_loader(sets, [n_per], bs, workers)
        it = iter(loader)
        first = next(it)  # worker start-up is not throughput
        t = time.perf_counter()
        for _ in range(n_batches):
            next(it)
        rate = n_batches * bs / (time.perf_counter() - t)
        del it
        return rate, first

    # the same seed: the same batches, crops, sizes and augmentation draws in all three
    full_rate, batch = loader_rate(False, False)
    load_rate, _ = loader_rate(True, False)
    defer_rate, deferred = loader_rate(True, True)

    dev = torch.device(args.device)
    b_def = {k: v.to(dev) if isinstance(v, torch.Tensor) else v for k, v in deferred.items()}
    apply_batch(dict(b_def))  # warm-up
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(5):
        apply_batch(dict(b_def))
    if dev.type == "cuda":
        torch.cuda.synchronize()
    apply_s = (time.perf_counter() - t) / 5
    model = KBRModel(cfg.model, cfg.loss).to(dev).train()
    if dev.type == "cuda":
        torch.set_float32_matmul_precision(cfg.train.matmul)  # as train.state.build_run
        torch.backends.cudnn.benchmark = True
        if args.amp == "bf16":
            model.autocast = lambda: torch.autocast("cuda", dtype=torch.bfloat16)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    b = {k: v.to(dev) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    if args.hw:  # a fixed training size (the loader's first batch has whatever AR-Aug drew)
        size = tuple(int(v) for v in args.hw.split("x"))
        for key in ("imgs", "aug"):
            x = b[key]
            b[key] = torch.nn.functional.interpolate(x.flatten(0, 1), size=size, mode="bilinear",
                                                     align_corners=False).unflatten(0, x.shape[:2])
    h, w = b["imgs"].shape[-2:]

    def step() -> None:
        loss, _ = model(b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize()

    step()  # warm-up (allocator, oneDNN/cuDNN plans)
    sync()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    step_s = (time.perf_counter() - t) / steps
    train_rate = bs / step_s
    print(f"config {args.config} device {args.device} batch {bs} image {h}x{w} workers {workers}"
          + (f" amp {args.amp}" if dev.type == "cuda" else ""))
    cores = max(1, min(workers, os.cpu_count() or 1))
    print(f"loader   {full_rate:8.2f} samples/s  full-size JPEG decode, photometric in the workers "
          f"({full_rate / cores:.2f} per loader core)")
    print(f"loader   {load_rate:8.2f} samples/s  reduced-scale DCT decode (data.jpeg_draft), photometric in the "
          f"workers ({load_rate / cores:.2f} per loader core): x{load_rate / full_rate:.2f}")
    print(f"loader   {defer_rate:8.2f} samples/s  reduced-scale DCT decode, photometric per batch on the device "
          f"(aug.photometric_on=device) ({defer_rate / cores:.2f} per loader core): x{defer_rate / load_rate:.2f} "
          f"over the line above, x{defer_rate / full_rate:.2f} over the first")
    print(f"device photometric {apply_s * 1000:.1f} ms/batch on {args.device} (apply_batch)")
    print(f"training {train_rate:8.2f} samples/s  ({step_s * 1000:.0f} ms/step)")
    verdict = "loader keeps up" if defer_rate >= train_rate else "LOADER-BOUND"
    print(f"ratio loader/train {defer_rate / train_rate:.2f} ({verdict})")
    wait_share = data_wait(cfg, data, bs, workers, dev, model, opt, args.wait_steps) if args.wait_steps else None
    if wait_share is not None:
        print(f"data-wait share of a training step (loader and training together, {args.wait_steps} steps, "
              f"photometric on the device): {wait_share * 100:.1f} %")
    if dev.type == "cuda":
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as fc:
            step()
        flops = fc.get_total_flops()
        print(f"peak memory {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB; "
              f"{flops / 1e12:.2f} TFLOP/step; MFU {flops / step_s / (args.peak_tflops * 1e12) * 100:.1f} % "
              f"of {args.peak_tflops:.0f} TFLOP/s")
    tmp.cleanup()


if __name__ == "__main__":
    main()
