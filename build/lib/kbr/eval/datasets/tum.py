"""TUM RGB-D (Sturm et al. 2012): associated RGB/depth pairs from the sequences found under ``SRC``.

Official layout (one folder per ``.tgz``)::

    SRC/rgbd_dataset_freiburg1_xyz/rgb.txt          # "# ..." header, then "TIMESTAMP rgb/TIMESTAMP.png"
    SRC/rgbd_dataset_freiburg1_xyz/depth.txt
    SRC/rgbd_dataset_freiburg1_xyz/rgb/1305031102.175304.png
    SRC/rgbd_dataset_freiburg1_xyz/depth/1305031102.160407.png   # uint16, depth = value / 5000 (m)

Pairs are associated like the TUM ``associate.py`` tool (closest timestamps first, at most 0.02 s apart).
As in KBR, freiburg2 sequences keep every third pair, and at most 2500 pairs are drawn (seed 42), then
sorted. A split file with lines ``SEQUENCE rgb/TS.png depth/TS.png`` (KBR's ``test_files.txt``) overrides
this. K: the per-camera calibration published by TUM; ``cloud`` is False (as KBR).
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, read_lines, read_png_depth, require
from kbr.eval.geometry import intrinsics
from kbr.eval.targets import save_targets

K_FREIBURG = {"freiburg1": (517.3, 516.5, 318.6, 255.3), "freiburg2": (520.9, 521.0, 325.1, 249.7),
              "freiburg3": (535.4, 539.2, 320.1, 247.6)}
K_DEFAULT = (525.0, 525.0, 319.5, 239.5)


def read_list(path: Path) -> dict[float, str]:
    """``timestamp -> relative file`` from a TUM ``rgb.txt``/``depth.txt``."""
    out = {}
    for row in read_lines(path):
        if len(row) >= 2:
            out[float(row[0])] = row[1]
    return out


def associate(a: dict[float, str], b: dict[float, str], max_dt: float = 0.02) -> list[tuple[float, float]]:
    """Greedy one-to-one matching of timestamps, closest pairs first, ``|ta - tb| < max_dt``; sorted by ``ta``."""
    tb = np.array(sorted(b))
    cands = []
    for t in a:
        lo, hi = np.searchsorted(tb, [t - max_dt, t + max_dt])
        cands += [(abs(t - s), t, s) for s in tb[lo:hi] if abs(t - s) < max_dt]
    cands.sort()
    used_a, used_b, out = set(), set(), []
    for _, x, y in cands:
        if x not in used_a and y not in used_b:
            used_a.add(x)
            used_b.add(y)
            out.append((x, float(y)))
    return sorted(out)


def camera_K(seq: str) -> np.ndarray:
    """(4, 4) intrinsics of the TUM camera that recorded sequence ``seq`` (freiburg1/2/3, else the default)."""
    return intrinsics(*next((v for k, v in K_FREIBURG.items() if k in seq), K_DEFAULT))


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = 2500, seed: int = 42,
            protocol: str = "kbr") -> int:
    """Convert associated TUM RGB-D pairs into the targets NPZ ``out``.

    Args:
        src: a sequence folder (with ``rgb.txt``) or a folder of them.
        out: the targets NPZ to write.
        split: lines ``SEQUENCE rgb/TS.png depth/TS.png`` (overrides the association).
        limit: at most N pairs, drawn at random and sorted (KBR: 2500; 0 or None for all).
        seed: the draw's seed.
        protocol: recorded in the NPZ (TUM converts the same under both).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
    """
    if split:
        items = [(r[0], r[1], r[2]) for r in read_lines(split)]
    else:
        seqs = [src] if (src / "rgb.txt").is_file() else sorted(p for p in src.iterdir() if (p / "rgb.txt").is_file())
        if not seqs:
            raise MissingDataset(f"TUM RGB-D: no sequence folders with rgb.txt under {src}")
        items = []
        for seq in seqs:
            rgb = read_list(seq / "rgb.txt")
            depth = read_list(require(seq / "depth.txt", "TUM depth.txt"))
            pairs = associate(rgb, depth)
            if "freiburg2" in seq.name:
                pairs = pairs[::3]
            items += [(seq.name if seq != src else ".", rgb[a], depth[b]) for a, b in pairs]
        if limit and len(items) > limit:
            random.Random(seed).shuffle(items)
            items = sorted(items[:limit])
    if not items:
        raise MissingDataset(f"TUM RGB-D: no associated RGB/depth pairs under {src}")
    depths, Ks, images = [], [], []
    for seq, rgb, dep in items:
        base = src if seq == "." else src / seq
        images.append(require(base / rgb, "TUM image"))
        depths.append(read_png_depth(require(base / dep, "TUM depth"), 5000.0))
        Ks.append(camera_K(base.resolve().name))
    save_targets(out, depths, np.stack(Ks), images=images, dataset="tum", protocol=protocol)
    return len(depths)
