"""Labelled panels: the input, the prediction, and, with ground truth, the ground truth and an error map.

One row per image, one labelled column each, colour bars with their values:

- without ground truth: ``input | prediction | bar``, the model's scaled disparity on its own 5th-95th percentile
  (``eval.viz``), as before;
- with ground truth: ``input | prediction | ground truth | bar | error | bar``. The prediction is drawn as scoring
  sees it (``eval.score.aligned_prediction``: resized to the ground truth, least-squares aligned, clipped), so it
  and the ground truth are both disparity in 1/m on one shared range (the ground truth's percentiles), and the same
  colour is the same depth in both. The error is each valid pixel's AbsRel, ``|p - t| / t`` in %, from 0 to its
  95th percentile; pixels without ground truth are grey.

The authors' visualiser (slowtv_monodepth ``src/utils/viz.py``) colours a disparity map alone; the ground truth and
error columns are ours.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

LABEL_H = 16  # the strip above each column holding its label
GREY = (128, 128, 128)


def _resized(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    if rgb.shape[:2] == tuple(hw):
        return rgb
    return np.asarray(Image.fromarray(rgb).resize((hw[1], hw[0]), Image.Resampling.BILINEAR))


def _labelled(column: np.ndarray, label: str) -> np.ndarray:
    """``column`` under a white strip holding ``label``."""
    from PIL import Image, ImageDraw

    strip = Image.new("RGB", (column.shape[1], LABEL_H), (255, 255, 255))
    ImageDraw.Draw(strip).text((3, 2), label, fill=(0, 0, 0))
    return np.concatenate([np.asarray(strip), column], axis=0)


def error_map(aligned: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 AbsRel of each scored pixel, ``100 |p - t| / t`` (%), NaN where ``mask`` is False."""
    err = np.full(depth.shape, np.nan, dtype=np.float32)
    err[mask] = 100.0 * np.abs(aligned[mask] - depth[mask]) / depth[mask]
    return err


def panel_row(image: np.ndarray, pred: np.ndarray, depth: np.ndarray | None = None, cfg=None, cmap: str = "turbo",
              vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """One labelled row (see the module docstring).

    Args:
        image: (h, w, 3) uint8 input.
        pred: (h', w') scaled disparity.
        depth: optional (H, W) ground-truth depth in metres (0 = invalid): adds the ground truth and the error.
        cfg: the ``eval.score.ScoreConfig`` to align with (default: lsqr, the ``kbr`` protocol, median scaling where
            the fit is degenerate).
        cmap: the disparity colour map.
        vmin: the disparity at the bottom of the colour map (default: percentiles; with ground truth in 1/m).
        vmax: the disparity at the top.

    Returns:
        (LABEL_H + H, W_total, 3) uint8.
    """
    from kbr.eval.viz import colour_bar, colourise, disparity_range

    if depth is None:
        h, w = image.shape[:2]
        lo, hi = disparity_range(pred, vmin, vmax)
        cols = [(image, "input"), (_resized(colourise(pred, cmap, lo, hi), (h, w)), "prediction (disparity)"),
                (colour_bar(h, lo, hi, cmap), "")]
        return np.concatenate([_labelled(c, t) for c, t in cols], axis=1)
    from kbr.eval.align import DegenerateAlignment
    from kbr.eval.geometry import to_inv
    from kbr.eval.score import ScoreConfig, aligned_prediction

    cfg = cfg or ScoreConfig(cloud=False, fallback="median")
    depth = np.asarray(depth, dtype=np.float32)
    h, w = depth.shape
    try:
        aligned, mask = aligned_prediction(pred, depth, cfg)
    except DegenerateAlignment:
        aligned, mask = np.zeros_like(depth), np.zeros(depth.shape, bool)
    gt_disp, pred_disp = to_inv(np.where(depth > 0, depth, 0)), to_inv(aligned)
    lo, hi = disparity_range(gt_disp, vmin, vmax)
    err = error_map(aligned, depth, mask)
    e_hi = float(np.percentile(err[mask], 95)) if mask.any() else 1.0
    err_rgb = colourise(np.where(mask, err + 1e-9, 0), "magma", 0.0, max(e_hi, 1e-6))  # 0 % stays a colour
    err_rgb[~mask] = GREY
    cols = [(_resized(image, (h, w)), "input"), (colourise(pred_disp, cmap, lo, hi), "prediction (aligned)"),
            (colourise(gt_disp, cmap, lo, hi), "ground truth"), (colour_bar(h, lo, hi, cmap, label="disp 1/m"), ""),
            (err_rgb, "AbsRel error"), (colour_bar(h, 0.0, max(e_hi, 1e-6), "magma", label="AbsRel %"), "")]
    return np.concatenate([_labelled(c, t) for c, t in cols], axis=1)


def stack_rows(rows: list[np.ndarray]) -> np.ndarray:
    """Rows of different widths one under the other, padded white on the right."""
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows])


def write_panels(folder: Path, images: Iterable, pred, names: Sequence[str] | None = None, depths=None,
                 cmap: str = "turbo", vmin: float | None = None, vmax: float | None = None, cfg=None) -> list[Path]:
    """Write ``<name>.png`` per image: its labelled row (``panel_row``).

    Args:
        folder: output folder (created).
        images: paths or (H, W, 3) uint8 arrays, in the order of ``pred``.
        pred: (N, h, w) disparity, or a list of (h_i, w_i) maps.
        names: output stems (default ``00000``, ``00001``, ...).
        depths: optional ground truth: an ``eval.targets.Targets`` or N (H_i, W_i) depth maps.
        cmap: a matplotlib colour map.
        vmin: the disparity at the bottom of the colour map for every image (default: each image's percentiles).
        vmax: the disparity at the top.
        cfg: the ``eval.score.ScoreConfig`` to align with (see ``panel_row``); default for ``Targets`` of a known
            dataset: its depth cap and crop under its protocol, as ``kbr eval score`` applies them.

    Returns:
        The written paths.
    """
    from PIL import Image

    from kbr.eval.predict import read_image
    from kbr.eval.score import ScoreConfig
    from kbr.eval.targets import Targets

    if cfg is None and isinstance(depths, Targets) and depths.spec is not None:
        protocol = depths.protocol or "kbr"
        cfg = ScoreConfig(max_depth=depths.spec.max_depth, crop=depths.spec.crop_for(protocol), cloud=False,
                          fallback="median", protocol=protocol)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for i, src in enumerate(images):
        depth = None if depths is None else (depths.item(i)[0] if isinstance(depths, Targets) else depths[i])
        row = panel_row(read_image(src), pred[i], depth, cfg, cmap, vmin, vmax)
        path = folder / f"{names[i] if names is not None else f'{i:05d}'}.png"
        path.parent.mkdir(parents=True, exist_ok=True)  # (a name may keep its sub-folder)
        Image.fromarray(row).save(path)
        written.append(path)
    return written
