"""``kbr train show-batch``: the first training samples of a run, as the network will see them.

:func:`show_batch` draws the samples epoch 0 of a run with the config's seed would train on first (the
training sampler, datasets and augmentations of ``train.trainer``), then writes

- ``OUT/batch.png``: per sample a row: the stored target frame with the region the sample covers drawn on
  it, then the target and both supports as the network sees them (augmented, at the network input size),
  under a line with the video, frame, support gap ``k``, the AR-Aug ratio and the applied augmentations;
- ``OUT/batch.json``: a list with per sample ``dataset``, ``video_id``, ``frame``, ``k``, ``src_hw`` (stored
  frame size), ``crop_hw`` (size in stored pixels of the region the sample covers), ``box`` (that region's
  ``y0, x0, h, w``), ``out_hw`` (network input size), ``K`` (3x3 at ``out_hw``; null when the index has no
  intrinsics for the frame) and ``augs`` (names applied, e.g. ``flip``, ``araug 4/3``, ``jitter``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from kbr.train.config import Config
from kbr.train.data import SupportDataset, load_image
from kbr.train.loader import MixedBatchSampler, MixedDataset, build_datasets, mixing

TILE_H = 160  # display height of every image of a row
GAP, TEXT_H = 6, 16


def draw_samples(cfg: Config, data: Sequence[str | Path], n: int = 16) -> tuple[list[SupportDataset], list[dict]]:
    """The first ``n`` training samples of epoch 0 of a run of ``cfg`` on ``data`` (seed: ``cfg.seed``).

    Returns:
        (the training datasets, the samples of ``SupportDataset.__getitem__`` with ``dataset`` set).
    """
    sets = build_datasets(cfg, data, "train")  # the run's datasets, built exactly as ``fit`` builds them
    bs = cfg.data.batch_size
    n_per = [max(s.spec.n_per_epoch or 0, bs) for s in sets]
    sampler = MixedBatchSampler([len(s) for s in sets], n_per, bs, cfg.seed, **mixing(cfg.data, sets))
    mixed = MixedDataset(sets)
    keys = [key for batch in sampler.batches() for key in batch][:n]
    return sets, [mixed[key] for key in keys]


def record(sets: Sequence[SupportDataset], item: dict) -> dict:
    """The ``batch.json`` entry of a sample."""
    ds = sets[item["dataset"]]
    m = item["meta"]
    return {"dataset": ds.spec.name, "video_id": m["video_id"], "frame": m["frame"], "k": int(item["k"]),
            "src_hw": m["src_hw"], "crop_hw": m["crop_hw"], "box": m["box"], "out_hw": m["out_hw"],
            "K": item["K"].tolist() if item["has_K"] else None, "augs": m["augs"]}


def _tile(x: torch.Tensor) -> Image.Image:
    """(3, h, w) in [0, 1] -> an RGB image ``TILE_H`` high."""
    arr = (x.clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    im = Image.fromarray(arr)
    return im.resize((max(1, round(im.width * TILE_H / im.height)), TILE_H), Image.Resampling.BILINEAR)


def render(sets: Sequence[SupportDataset], items: Sequence[dict]) -> Image.Image:
    """The ``batch.png`` picture: one row per sample (stored target with its crop box, then the network's views)."""
    rows = []
    for it in items:
        ds, m = sets[it["dataset"]], it["meta"]
        H, W = m["src_hw"]
        disp = (TILE_H, max(1, round(W * TILE_H / H)))
        stored, _ = load_image(ds.spec.root / str(ds.cols["path"][it["row"]]), disp, draft=True)
        first = _tile(stored)
        y0, x0, h, w = m["box"]
        s = TILE_H / H
        ImageDraw.Draw(first).rectangle([x0 * s, y0 * s, (x0 + w) * s - 1, (y0 + h) * s - 1], outline=(255, 40, 40),
                                        width=2)
        tiles = [first] + [_tile(v) for v in it["aug"]]
        label = (f"{ds.spec.name} {m['video_id']} frame {m['frame']}  k={it['k']}  "
                 f"{'AR ' + m['ratio'] if m['ratio'] else 'no crop'}  {m['crop_hw'][0]}x{m['crop_hw'][1]} -> "
                 f"{m['out_hw'][0]}x{m['out_hw'][1]}  [{', '.join(m['augs']) or 'none'}]"
                 f"  |  stored, target, -{it['k']}, +{it['k']}")
        rows.append((label, tiles))
    width = max(sum(t.width for t in tiles) + GAP * (len(tiles) + 1) for _, tiles in rows)
    canvas = Image.new("RGB", (width, len(rows) * (TILE_H + TEXT_H + GAP) + GAP), (24, 24, 24))
    draw = ImageDraw.Draw(canvas)
    y = GAP
    for label, tiles in rows:
        draw.text((GAP, y), label, fill=(230, 230, 230))
        x = GAP
        for t in tiles:
            canvas.paste(t, (x, y + TEXT_H))
            x += t.width + GAP
        y += TILE_H + TEXT_H + GAP
    return canvas


def show_batch(cfg: Config, data: Sequence[str | Path], out: str | Path, n: int = 16) -> list[dict]:
    """Write ``out/batch.png`` and ``out/batch.json`` for the first ``n`` training samples of a run.

    Args:
        cfg: the resolved config (its ``seed`` picks the samples, as in ``fit``).
        data: curated dataset folders ``DIR/<dataset>``.
        out: the folder to write into (created).
        n: samples to show.

    Returns:
        The ``batch.json`` records.

    Raises:
        DataError: a dataset that cannot be trained on.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sets, items = draw_samples(cfg, data, n)
    records = [record(sets, it) for it in items]
    render(sets, items).save(out / "batch.png")
    (out / "batch.json").write_text(json.dumps(records, indent=1))
    return records
