"""SYNS-Patches (Spencer et al. 2022; the MDEC challenge set).

Official layout::

    SRC/splits/{val,test}_files.txt        # lines "SEQ IMAGE", e.g. "01 00.png"
    SRC/01/images/00.png                    # 376x1242 RGB
    SRC/01/depths/00.npy                    # float depth in metres, 0 = invalid (val only; test is withheld)
    SRC/01/edges/00.png                     # depth-boundary mask

The virtual camera has KITTI's field of view (25.46 x 84.10 degrees) at 376x1242, as in the devkit.
The val and test splits are two datasets, ``syns_val`` and ``syns_test`` (the authors' ``cfg/eval/syns_val.yaml``
and ``syns_test.yaml``): their results are never averaged together.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, apply_limit, read_lines, read_npy, require, require_depth
from kbr.eval.geometry import intrinsics, resize_K
from kbr.eval.targets import save_targets

FOV_DEG = (25.46, 84.10)  # (vertical, horizontal)
SHAPE = (376, 1242)


def syns_K(hw: tuple[int, int] = SHAPE) -> np.ndarray:
    """(4, 4) intrinsics of the SYNS-Patches virtual camera at (H, W)."""
    h, w = SHAPE
    cx, cy = w // 2, h // 2
    K = intrinsics(cx / math.tan(math.radians(FOV_DEG[1]) / 2), cy / math.tan(math.radians(FOV_DEG[0]) / 2), cx, cy)
    return resize_K(K, SHAPE, hw) if tuple(hw) != SHAPE else K


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None, mode: str = "val",
            protocol: str = "kbr") -> int:
    """Convert SYNS-Patches depth and edges into the targets NPZ ``out``.

    Args:
        src: the SYNS-Patches root.
        out: the targets NPZ to write.
        split: lines ``SEQ IMAGE`` (default: ``splits/<mode>_files.txt``).
        limit: first N items (0 or None for all).
        mode: ``val`` or ``test`` (the test split's depth is withheld): the dataset written is ``syns_<mode>``.
        protocol: recorded in the NPZ (SYNS-Patches converts the same under both).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
        ValueError: a malformed split line.
    """
    if mode not in ("val", "test"):
        raise ValueError(f"SYNS-Patches mode must be val or test, got {mode!r}")
    split = Path(split) if split else src / "splits" / f"{mode}_files.txt"
    require(split, "SYNS-Patches split file")
    depths, edges, images, Ks = [], [], [], []
    for row in apply_limit(read_lines(split), limit):
        if len(row) != 2:
            raise ValueError(f"{split}: bad line {' '.join(row)!r} (expected 'SEQ IMAGE')")
        seq, name = row
        image = require(src / seq / "images" / name, "SYNS-Patches image")
        dfile = src / seq / "depths" / Path(name).with_suffix(".npy")
        if not dfile.is_file():
            raise MissingDataset(f"SYNS-Patches depth not found: {dfile} (the test split's depth is withheld; "
                                 "score it on the challenge server, or use --opt mode=val)")
        depth = require_depth(read_npy(dfile).astype(np.float32).squeeze(), dfile)
        efile = src / seq / "edges" / name
        if efile.is_file():
            from PIL import Image

            with Image.open(efile) as im:
                edge = np.asarray(im.convert("L")) > 0
            if edge.shape != depth.shape:
                raise ValueError(f"{efile}: edge map {edge.shape} does not match depth {depth.shape}")
            edges.append(edge)
        depths.append(depth)
        images.append(image)
        Ks.append(syns_K(depth.shape))
    if edges and len(edges) != len(depths):
        raise ValueError(f"{src}: edge maps exist for only {len(edges)} of {len(depths)} items")
    save_targets(out, depths, np.stack(Ks), edge=edges or None, images=images, dataset=f"syns_{mode}",
                 protocol=protocol)
    return len(depths)
