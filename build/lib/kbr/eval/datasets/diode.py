"""DIODE (Vasiljevic et al. 2019), validation split, indoor or outdoor scenes.

Official layout (``val.tar.gz``)::

    SRC/val/{indoors,outdoor}/scene_00019/scan_00183/00019_00183_indoors_000_010.png
                                                     00019_00183_indoors_000_010_depth.npy       # (768, 1024, 1)
                                                     00019_00183_indoors_000_010_depth_mask.npy  # (768, 1024)

``SRC`` may also be the ``val`` folder itself. Depth is multiplied by its mask (0 = invalid). DIODE ships no
per-image calibration; K holds the nominal intrinsics from its documentation (fx 886.81, fy 927.06, cx 512,
cy 384) and ``cloud`` is False, so scoring reports delta < 1.25 instead of point-cloud metrics (as KBR).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, apply_limit, read_npy, require
from kbr.eval.geometry import intrinsics
from kbr.eval.targets import save_targets

NOMINAL = (886.81, 927.06, 512.0, 384.0)


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None, scene: str = "indoors",
            protocol: str = "kbr") -> int:
    """Convert DIODE's validation depth (masked) into the targets NPZ ``out``.

    Args:
        src: the DIODE root (holding ``val/``, or the ``val`` folder itself).
        out: the targets NPZ to write.
        split: the official data_list CSV (default: every scan under the scene folder).
        limit: first N items (0 or None for all).
        scene: ``indoors`` or ``outdoor``.
        protocol: recorded in the NPZ (DIODE converts the same under both).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
        ValueError: an unknown scene.
    """
    if scene not in ("indoors", "outdoor"):
        raise ValueError(f"DIODE scene must be indoors or outdoor, got {scene!r}")
    root = next((p for p in (src / "val" / scene, src / scene) if p.is_dir()), None)
    if root is None:
        raise MissingDataset(f"DIODE {scene} not found: {src / 'val' / scene}")
    if split:  # official data_list CSV: first column is the image path relative to the DIODE root
        files = []
        for line in Path(split).read_text().splitlines():
            rel = line.split(",")[0].strip()
            if rel:
                files.append(src / rel if (src / rel).exists() else src.parent / rel)
        files = [f.with_name(f.stem + "_depth.npy") for f in files]
    else:
        files = sorted(root.glob("scene_*/scan_*/*_depth.npy"))
    files = apply_limit(files, limit)
    if not files:
        raise MissingDataset(f"DIODE {scene}: no *_depth.npy under {root}")
    depths, images = [], []
    for f in files:
        stem = f.name.removesuffix("_depth.npy")
        image = require(f.with_name(stem + ".png"), "DIODE image")
        mask = read_npy(require(f.with_name(stem + "_depth_mask.npy"), "DIODE depth mask")).astype(bool)
        depth = read_npy(f).astype(np.float32).squeeze()
        if depth.shape != mask.shape:
            raise ValueError(f"{f}: depth {depth.shape} and mask {mask.shape} differ")
        depths.append(depth * mask)
        images.append(image)
    Ks = np.stack([intrinsics(*NOMINAL)] * len(depths))
    save_targets(out, depths, Ks, images=images, dataset=f"diode_{scene}", protocol=protocol)
    return len(depths)
