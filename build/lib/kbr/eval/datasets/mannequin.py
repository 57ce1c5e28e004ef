"""Mannequin Challenge (Li et al. 2019), test split, with multi-view-stereo depth.

The official release holds only camera trajectories and YouTube ids; depth for evaluation comes from a
COLMAP reconstruction of each clip (KBR's ``compute_mannequin_depth.py``). This converter reads that layout::

    SRC/splits/test_files.txt        # lines "SEQ STEM": KBR's 1000-frame subset (required, see below)
    SRC/test/<seq>/calibration.txt   # "N OFFSET", then per frame 6 lines: "y0 y1 x0 x1", "fx fy cx cy",
                                     #   three rows of R, one row of t
    SRC/test/<seq>/00012.jpg         # frame, named by index (OFFSET + i)
    SRC/test/<seq>/00012.npy         # float depth (m), 0 = invalid

The split file is required: KBR scores the 1000 frames of the authors' ``test_files.txt``
(jspenmar/slowtv_monodepth ``api/data/splits/MannequinChallenge/splits/test_files.txt``, drawn with seed 42 by
``src/devkits/mannequin.py`` ``create_split``). Without it the converter stops and says so, rather than
silently scoring every frame; ``--opt all_frames=1`` scores every frame on purpose.

K is rescaled to the depth map from the size it is calibrated at. ``kbr``: 1080x1920, as the authors' export
does (``api/data/export_gt/mannequin.py``: ``resize_K(K, depth.shape, shape=MannequinDataset.SHAPE)`` with
``SHAPE = 1080, 1920`` in ``src/datasets/mannequin.py``). ``corrected``: the size ``calibration.txt`` gives for
the frame (``y1 - y0 + 1`` x ``x1 - x0 + 1``). The two agree for full 1080x1920 frames. Mixed depth-map sizes
are zero-padded (``shape`` records each).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, apply_limit, read_lines, read_npy, require
from kbr.eval.geometry import intrinsics, resize_K
from kbr.eval.targets import save_targets

KBR_SHAPE = (1080, 1920)  # the size the authors' export takes every K to be calibrated at


def read_calibration(path: Path) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
    """``stem -> (K (4, 4), (H, W) at which K holds)`` from a Mannequin ``calibration.txt``."""
    rows = read_lines(path)
    if not rows or len(rows[0]) != 2:
        raise ValueError(f"{path}: first line must be 'N OFFSET'")
    n, offset = int(rows[0][0]), int(rows[0][1])
    body = rows[1:]
    if len(body) != 6 * n:
        raise ValueError(f"{path}: expected {6 * n} lines after the header for {n} frames, got {len(body)}")
    out = {}
    for i in range(n):
        y0, y1, x0, x1 = (int(x) for x in body[6 * i])
        fx, fy, cx, cy = (float(x) for x in body[6 * i + 1])
        out[f"{i + offset:05d}"] = (intrinsics(fx, fy, cx, cy), (y1 - y0 + 1, x1 - x0 + 1))
    return out


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None, mode: str = "test",
            all_frames: int = 0, protocol: str = "kbr") -> int:
    """Convert Mannequin Challenge multi-view-stereo depth into the targets NPZ ``out``.

    Args:
        src: the root holding ``<mode>/<seq>/`` and optionally ``splits/``.
        out: the targets NPZ to write.
        split: lines ``SEQ STEM`` (default: ``splits/<mode>_files.txt``; required unless ``all_frames``).
        limit: first N items (0 or None for all).
        mode: the split folder, ``test`` by default.
        all_frames: 1 to score every ``.npy`` when there is no split file (not KBR's protocol).
        protocol: ``kbr`` (K calibrated at 1080x1920) or ``corrected`` (K at the calibrated size).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
    """
    root = src / mode
    if not root.is_dir():
        raise MissingDataset(f"Mannequin Challenge {mode} depth not found: {root}")
    split = Path(split) if split else src / "splits" / f"{mode}_files.txt"
    if split.is_file():
        items = [(r[0], f"{int(r[1]):05d}") for r in read_lines(split)]
    elif int(all_frames):
        items = [(p.parent.name, p.stem) for p in sorted(root.glob("*/*.npy"))]
    else:
        raise MissingDataset(f"Mannequin Challenge split file not found: {split} (KBR scores the 1000 frames of the "
                             "authors' api/data/splits/MannequinChallenge/splits/test_files.txt: put it there or pass "
                             "--split FILE; --opt all_frames=1 scores every frame instead)")
    items = apply_limit(items, limit)
    if not items:
        raise MissingDataset(f"Mannequin Challenge: no depth (.npy) under {root}")
    calibs: dict[str, dict] = {}
    depths, Ks, images = [], [], []
    for seq, stem in items:
        if seq not in calibs:
            calibs[seq] = read_calibration(require(root / seq / "calibration.txt", "Mannequin calibration"))
        if stem not in calibs[seq]:
            raise ValueError(f"{root / seq / 'calibration.txt'}: no frame {stem}")
        depth = read_npy(require(root / seq / f"{stem}.npy", "Mannequin depth")).astype(np.float32).squeeze()
        image = next((root / seq / f"{stem}{s}" for s in (".jpg", ".png") if (root / seq / f"{stem}{s}").is_file()),
                     None)
        if image is None:
            raise MissingDataset(f"Mannequin frame not found: {root / seq / stem}.jpg")
        K, hw = calibs[seq][stem]
        depths.append(depth)
        Ks.append(resize_K(K, KBR_SHAPE if protocol == "kbr" else hw, depth.shape))
        images.append(image)
    save_targets(out, depths, np.stack(Ks), images=images, dataset="mannequin", protocol=protocol)
    return len(depths)
