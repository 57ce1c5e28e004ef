"""MPI Sintel (Butler et al. 2012): the training set's synthetic depth, all frames (as KBR).

Official layout (``MPI-Sintel-depth-training-20150305.zip`` + the images from ``MPI-Sintel-complete.zip``)::

    SRC/training/depth/alley_1/frame_0001.dpt          # 'PIEH' tag 202021.25, int32 W, int32 H, float32 depth
    SRC/training/camdata_left/alley_1/frame_0001.cam   # tag, 3x3 float64 intrinsics, 3x4 float64 extrinsics
    IMAGES/training/final/alley_1/frame_0001.png       # IMAGES defaults to SRC; --opt pass=clean for clean

``training`` may also be named ``train`` (KBR's copy).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, apply_limit, read_lines, require
from kbr.eval.geometry import pad_K
from kbr.eval.targets import save_targets

TAG_FLOAT = 202021.25


def read_dpt(path: Path) -> np.ndarray:
    """(H, W) float32 depth from a Sintel ``.dpt`` file."""
    with open(path, "rb") as f:
        tag = np.fromfile(f, dtype="<f4", count=1)
        if tag.size != 1 or tag[0] != TAG_FLOAT:
            raise ValueError(f"{path}: not a Sintel .dpt file (bad tag)")
        w, h = (int(x) for x in np.fromfile(f, dtype="<i4", count=2))
        if not (0 < w < 100_000 and 0 < h < 100_000):
            raise ValueError(f"{path}: bad size {w}x{h}")
        data = np.fromfile(f, dtype="<f4", count=w * h)
    if data.size != w * h:
        raise ValueError(f"{path}: truncated ({data.size} of {w * h} values)")
    return data.reshape(h, w)


def read_cam(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(K (4, 4) float32, extrinsics (3, 4) float64) from a Sintel ``.cam`` file."""
    with open(path, "rb") as f:
        tag = np.fromfile(f, dtype="<f4", count=1)
        if tag.size != 1 or tag[0] != TAG_FLOAT:
            raise ValueError(f"{path}: not a Sintel .cam file (bad tag)")
        M = np.fromfile(f, dtype="<f8", count=9)
        N = np.fromfile(f, dtype="<f8", count=12)
    if M.size != 9 or N.size != 12:
        raise ValueError(f"{path}: truncated camera file")
    return pad_K(M.reshape(3, 3)), N.reshape(3, 4)


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None, images: str | None = None,
            protocol: str = "kbr", **opts) -> int:
    """Convert MPI Sintel's training depth into the targets NPZ ``out``.

    Args:
        src: the Sintel depth root (holding ``training/depth`` or ``train/depth``).
        out: the targets NPZ to write.
        split: lines ``SCENE FRAME`` (default: every ``.dpt``).
        limit: first N items (0 or None for all).
        images: the image root (default: ``src``).
        protocol: recorded in the NPZ (Sintel converts the same under both).
        **opts: ``pass`` (a keyword in Python): the image pass, ``final`` (default) or ``clean``.

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
    """
    pass_ = opts.get("pass", "final")
    sub = next((s for s in ("training", "train") if (src / s / "depth").is_dir()), None)
    if sub is None:
        raise MissingDataset(f"Sintel depth not found: {src / 'training' / 'depth'}")
    img_root = Path(images) if images else src
    if split:  # lines "SCENE FRAME", e.g. "alley_1 frame_0001"
        items = [(r[0], r[1]) for r in read_lines(split)]
    else:
        items = [(p.parent.name, p.stem) for p in sorted((src / sub / "depth").glob("*/*.dpt"))]
    items = apply_limit(items, limit)
    if not items:
        raise MissingDataset(f"Sintel: no .dpt files under {src / sub / 'depth'}")
    depths, Ks, paths = [], [], []
    for scene, frame in items:
        depth = read_dpt(require(src / sub / "depth" / scene / f"{frame}.dpt", "Sintel depth"))
        K, _ = read_cam(require(src / sub / "camdata_left" / scene / f"{frame}.cam", "Sintel camera"))
        image = next((img_root / s / pass_ / scene / f"{frame}.png" for s in ("training", "train")
                      if (img_root / s / pass_ / scene / f"{frame}.png").is_file()), None)
        if image is None:
            raise MissingDataset(f"Sintel image not found: {img_root / 'training' / pass_ / scene / f'{frame}.png'} "
                                 "(unpack MPI-Sintel-complete, or pass --images DIR)")
        depths.append(depth)
        Ks.append(K)
        paths.append(image)
    save_targets(out, depths, np.stack(Ks), images=paths, dataset="sintel", protocol=protocol)
    return len(depths)
