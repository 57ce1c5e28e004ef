"""KBR's batch-level aspect-ratio augmentation (AR-Aug).

As the authors compute it (jspenmar/slowtv_monodepth, src/core/aspect_ratio.py: ``aspect_ratio_aug``,
``sample_crop``, ``sample_resize``), but planned per batch (:func:`ar_plan`) before any frame is decoded, so the
loader crops the stored frames and resizes each crop once (``train.data``) instead of cropping a copy already
resized to the network size (their src/datasets load SlowTV/Mannequin at 720x1280 and KITTI at 376x1242,
cfg/kbr/default.yaml ``dataset.*.train.shape``). The intrinsics follow every crop and resize. The switches
are ``train.augment.AugConfig``'s ``araug*`` fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from kbr.train.config import AugConfig
from kbr.train.geometry import crop_intrinsics, scale_intrinsics

# (w, h): 5 portrait, 1 square and 10 landscape ratios of KBR's AR-Aug.
AR_RATIOS: tuple[tuple[int, int], ...] = (
    (6, 13), (9, 16), (3, 5), (2, 3), (4, 5), (1, 1),
    (5, 4), (4, 3), (3, 2), (14, 9), (5, 3), (16, 9), (2, 1), (24, 10), (33, 10), (18, 5),
)


def ar_label(ratio: tuple[int, int]) -> str:
    """The authors' label of a ratio ``(w, h)``: ``"4/3"``."""
    return f"{ratio[0]}/{ratio[1]}"


def sample_crop(shape: tuple[int, int], rng: np.random.Generator, scale: tuple[float, float] = (0.5, 1.0),
                n: int = 10) -> tuple[tuple[int, int], tuple[int, int]]:
    """A crop size of a random AR-Aug ratio: at least one side within ``scale`` of the image's.

    As ``sample_crop`` in the authors' ``src/core/aspect_ratio.py``: one of the 16 ratios uniformly; ``n``
    heights in ``[lo * H, hi * H)`` and ``n`` widths in ``[lo * W, hi * W)``; candidates ``(h, int(r * h))`` and
    ``(int(w / r), w)``; one of those inside the image uniformly. (The authors keep zero-sized candidates;
    here a side is at least 1 pixel.)

    Args:
        shape: (H, W) of the image the crop is taken from.
        rng: the batch's generator.
        scale: (lo, hi) share of a side.
        n: candidates per side.

    Returns:
        ((h, w) of the crop, the ratio as (w, h)).
    """
    H, W = int(shape[0]), int(shape[1])
    lo, hi = scale
    if not 0 < lo <= hi <= 1:
        raise ValueError(f"need 0 < lo <= hi <= 1, got {scale}")
    rw, rh = AR_RATIOS[rng.integers(len(AR_RATIOS))]
    r = rw / rh
    h_lo, w_lo = int(H * lo), int(W * lo)
    hs = rng.integers(h_lo, max(h_lo + 1, int(H * hi)), size=n)
    ws = rng.integers(w_lo, max(w_lo + 1, int(W * hi)), size=n)
    ch = np.concatenate([hs, (ws / r).astype(np.int64)])  # both families at once, as the authors do
    cw = np.concatenate([(r * hs).astype(np.int64), ws])
    valid = np.flatnonzero((ch >= 1) & (ch <= H) & (cw >= 1) & (cw <= W))
    if len(valid) == 0:  # impossible for lo <= hi < 1 (one family always fits); kept for tiny images
        return (H, W), (rw, rh)
    i = int(rng.choice(valid))
    return (int(ch[i]), int(cw[i])), (rw, rh)


def fit_pixels(shape: tuple[int, int], ref: tuple[int, int], eps: float = 0.8,
               multiple: int = 32) -> tuple[int, int]:
    """The size a crop is resized to: about its aspect, at most ``eps`` times the pixels of ``ref``.

    As ``sample_resize`` in the authors' ``src/core/aspect_ratio.py``: scale both sides by
    ``sqrt(pixels(ref) / pixels(shape))``, round each to the nearest multiple of ``multiple`` (Python's ``round``),
    then take ``multiple`` off both sides until the pixel count is at most ``eps * pixels(ref)``. Unlike the
    authors' loop, no side goes below ``multiple`` (theirs can reach 0 for extreme ratios of tiny references).

    Returns:
        (h, w), both multiples of ``multiple``.
    """
    n, n_ref = shape[0] * shape[1], ref[0] * ref[1]
    s = math.sqrt(n_ref / n)
    out = [max(multiple, round(s * x / multiple) * multiple) for x in shape]
    while out[0] * out[1] > n_ref * eps:
        if out[0] > multiple and out[1] > multiple:
            out = [x - multiple for x in out]
        elif max(out) > multiple:
            out = [x - multiple if x > multiple else x for x in out]
        else:
            break
    return out[0], out[1]


@dataclass(frozen=True)
class ARPlan:
    """One batch's geometry: what every sample of the batch crops and the size it is resized to.

    Attributes:
        crop_hw: (h, w) of the centre crop in pixels of the plan's source shape; None: the whole frame.
        out_hw: (h, w) the network sees.
        ratio: the AR-Aug ratio ``(w, h)`` when the batch is cropped, else None.
    """

    crop_hw: tuple[int, int] | None
    out_hw: tuple[int, int]
    ratio: tuple[int, int] | None = None

    @property
    def label(self) -> str | None:
        """``"4/3"`` for a cropped batch, else None."""
        return None if self.ratio is None else ar_label(self.ratio)


def ar_plan(src_hw: tuple[int, int], net_hw: tuple[int, int], cfg: AugConfig, rng: np.random.Generator) -> ARPlan:
    """Draw one batch's AR-Aug geometry for frames stored at ``src_hw`` (as ``aspect_ratio_aug`` of the authors).

    With probability ``cfg.araug`` a crop of :func:`sample_crop` resized by :func:`fit_pixels` to at most
    ``cfg.araug_eps`` of the reference pixels. Otherwise ``cfg.araug_skip`` decides: ``ref`` (the authors') fits
    the frame into ``ref``'s pixel count at its own aspect (``eps`` 1; a 720x1280 frame becomes 352x640, KITTI's
    376x1242 256x864; left as is when it equals ``ref``), ``size`` resizes to the dataset's network size.
    With ``cfg.araug == 0`` the ``ref`` rule starts from the network size, as the authors' ``no_ar_aug`` config
    loads frames at it (cfg/kbr/no_ar_aug.yaml: 384x640, KITTI 192x640, which their ``ref_shape`` 384x640 then
    turns into 256x896); validation (``AugConfig.off()``) always gets the network size.

    Args:
        src_hw: (H, W) of the stored frames.
        net_hw: the dataset's network size (``data.size`` / ``data.sizes``).
        cfg: ``araug``, ``araug_scale``, ``araug_ref`` (None: ``net_hw``), ``araug_eps``, ``araug_skip``.
        rng: the batch's generator.
    """
    net_hw = (int(net_hw[0]), int(net_hw[1]))
    ref = tuple(cfg.araug_ref) if cfg.araug_ref else net_hw
    if cfg.araug > 0 and rng.random() < cfg.araug:
        crop, ratio = sample_crop(src_hw, rng, cfg.araug_scale)
        return ARPlan(crop, fit_pixels(crop, ref, cfg.araug_eps), ratio)
    if cfg.araug_skip == "size":
        return ARPlan(None, net_hw)
    if cfg.araug_skip != "ref":
        raise ValueError(f"araug_skip must be 'ref' or 'size', got {cfg.araug_skip!r}")
    base = (int(src_hw[0]), int(src_hw[1])) if cfg.araug > 0 else net_hw
    return ARPlan(None, base if base == ref else fit_pixels(base, ref, 1.0))


def plan_box(hw: tuple[int, int], plan: ARPlan, src_hw: tuple[int, int]) -> tuple[float, float, int, int]:
    """The centre crop ``(y0, x0, h, w)`` of ``plan`` on a frame stored at ``hw`` (pixels; y0, x0 may be x.5).

    A frame of the plan's source shape gets the plan's crop exactly; a frame of another size gets a crop of
    the same aspect and the same share of its pixels (shrunk to fit), so one batch can mix stored sizes.
    """
    H, W = int(hw[0]), int(hw[1])
    if plan.crop_hw is None:
        return 0.0, 0.0, H, W
    h, w = plan.crop_hw
    if (H, W) != tuple(src_hw):
        s = math.sqrt(H * W / (src_hw[0] * src_hw[1]))
        s = min(s, H / h, W / w)
        h, w = max(1, min(H, round(h * s))), max(1, min(W, round(w * s)))
    return (H - h) / 2, (W - w) / 2, int(h), int(w)


def box_intrinsics(K: torch.Tensor, box: tuple[float, float, float, float], size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics after cropping ``box`` (y0, x0, h, w) and resizing the crop to ``size`` (h, w): (*, 3, 3)."""
    y0, x0, h, w = box
    return scale_intrinsics(crop_intrinsics(K, x0, y0), size[1] / w, size[0] / h)
