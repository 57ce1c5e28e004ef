"""Fixtures for the train tests: small hand-made curated datasets (images + frames.parquet)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from PIL import Image

from curate.index import FRAMES, write_table
from tests.synth import texture

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def make_dataset(root: Path, name: str, *, videos: int = 2, segments: int = 2, per_segment: int = 12,
                 size: tuple[int, int] = (64, 48), category: str = "natural", K: bool = True,
                 val_last: int = 4, gap: int = 1, missing: tuple[int, ...] = ()) -> Path:
    """Write ``root/name/{frames,index}``: frames on a SlowTV-like grid (segment s holds s * 100 + j).

    Per video, the last ``val_last`` frames are val, the ``gap`` before them gap. Frames whose index within
    a segment is in ``missing`` are left out (to exercise missing supports). Returns ``root/name``.
    """
    w, h = size
    rows = []
    for v in range(videos):
        vid = f"{name}_v{v}"
        tex = texture(w + 4 * per_segment * segments, h + 8, seed=v)
        frames = [(s, s * 100 + j, j) for s in range(segments) for j in range(per_segment) if j not in missing]
        n = len(frames)
        for i, (s, f, j) in enumerate(frames):
            split = "val" if i >= n - val_last else "gap" if i >= n - val_last - gap else "train"
            rel = f"{name}/frames/{vid}/{s:04d}/{f:07d}.png"
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            x = 4 * (s * per_segment + j)
            Image.fromarray(np.ascontiguousarray(tex[4:4 + h, x:x + w])).save(p)
            rows.append({"dataset": name, "video_id": vid, "category": category, "subcategory": "", "segment": s,
                         "frame": f, "time_s": f / 10, "path": rel, "width": w, "height": h, "split": split,
                         "fx": 0.8 * w if K else None, "fy": 0.8 * w if K else None,
                         "cx": w / 2 if K else None, "cy": h / 2 if K else None})
    write_table(pa.Table.from_pylist(rows, schema=FRAMES), root / name / "index" / "frames.parquet")
    return root / name


@pytest.fixture(scope="session")
def mini(tmp_path_factory) -> Path:
    """A small handheld dataset with intrinsics (2 videos x 2 segments x 12 frames of 64x48)."""
    return make_dataset(tmp_path_factory.mktemp("data"), "mini")


def tiny_cfg(**over) -> dict:
    """The ``tiny`` config shrunk for unit tests: batch 2, 8 images an epoch, no workers."""
    from train.config import load_config

    sets = ["data.batch_size=2", "data.workers=0", "data.size=[48, 64]", "data.n_per_epoch={default: 8}",
            "data.val_batches=1", "train.ckpt_every=2", "train.log_every=1", "optim.warmup_steps=2"]
    sets += [f"{k}={v}" for k, v in over.items()]
    return load_config("tiny", sets)
