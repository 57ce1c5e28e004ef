"""Augmentations: photometric ops and the batch-level aspect-ratio augmentation (AR-Aug).

The photometric ops are colour jitter, photometric RandAugment and CutOut. AR-Aug is planned per batch
(:func:`ar_plan`) before any frame is decoded, so the loader crops the stored frames and resizes each crop
once (``train.data``); the intrinsics follow every crop, resize and flip.

Photometric ops take the stacked views of one sample, (N, 3, H, W) in [0, 1], so the target and its supports
get the same parameters; all randomness comes from a ``numpy.random.Generator`` passed in, so a sample is a
pure function of its seed (exact resumption, deterministic workers). The loss is computed on the un-augmented
views; only flips and AR-Aug (geometric) touch those, and they update K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from kornia.enhance import (
    adjust_contrast_with_mean_subtraction,
    adjust_hue,
    adjust_saturation,
    equalize,
    sharpness,
)

from train.checks import check_shape
from train.geometry import crop_intrinsics, scale_intrinsics

# (w, h): 6 portrait, 1 square, 9 landscape ratios of KBR's AR-Aug.
AR_RATIOS: tuple[tuple[int, int], ...] = (
    (6, 13), (9, 16), (3, 5), (2, 3), (4, 5), (1, 1),
    (5, 4), (4, 3), (3, 2), (14, 9), (5, 3), (16, 9), (2, 1), (24, 10), (33, 10), (18, 5),
)
RANDAUG_OPS = ("identity", "autocontrast", "equalize", "sharpness", "brightness", "color", "contrast")
FILL_MODES = ("white", "black", "grey", "colour", "noise")


@dataclass(frozen=True)
class AugConfig:
    """Probabilities and ranges (KBR defaults); a probability of 0 switches an augmentation off."""

    flip: float = 0.5
    jitter: float = 0.5
    brightness: tuple[float, float] = (0.8, 1.2)
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: tuple[float, float] = (-0.1, 0.1)  # fraction of a turn
    randaug: float = 0.3
    randaug_ops: int = 3
    cutout: float = 0.3
    cutout_frac: tuple[float, float] = (0.1, 0.5)  # box side as a fraction of the image side
    araug: float = 0.7
    araug_scale: tuple[float, float] = (0.5, 1.0)  # crop_min, crop_max of the authors' aspect_ratio_aug
    araug_ref: tuple[int, int] | None = None  # reference shape of the resize (None: the dataset's network size)
    araug_eps: float = 0.8  # a crop is resized to at most this share of the reference's pixels
    araug_skip: str = "ref"  # batches not cropped: "ref" (fit to the reference's pixels) or "size" (network size)
    photometric_on: str = "auto"  # where jitter/RandAugment/CutOut run: "loader", "device", "auto" (device on CUDA)

    @classmethod
    def from_dict(cls, section: dict) -> AugConfig:
        """The ``aug`` section of a resolved config (lists become tuples; unknown keys are ignored)."""
        known = cls.__dataclass_fields__
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in section.items() if k in known})

    @classmethod
    def off(cls) -> AugConfig:
        """Every augmentation switched off (validation)."""
        return cls(flip=0, jitter=0, randaug=0, cutout=0, araug=0, araug_skip="size")


def _check_views(x: torch.Tensor) -> None:
    check_shape(x, "N 3 H W", "views")


def color_jitter(x: torch.Tensor, brightness: float, contrast: float, saturation: float, hue: float,
                 order: tuple[int, ...] = (0, 1, 2, 3)) -> torch.Tensor:
    """torchvision-style colour jitter with given factors (kornia.enhance ops).

    Args:
        x: (N, 3, H, W) in [0, 1].
        brightness: multiplicative brightness factor (1 = unchanged).
        contrast: multiplicative contrast factor (1 = unchanged).
        saturation: multiplicative saturation factor (1 = unchanged).
        hue: shift as a fraction of a turn, in [-0.5, 0.5].
        order: order of the four ops (0 brightness, 1 contrast, 2 saturation, 3 hue).

    Returns:
        (N, 3, H, W) in [0, 1].
    """
    _check_views(x)
    for op in order:
        if op == 0:
            x = (x * brightness).clamp(0, 1)
        elif op == 1:
            x = adjust_contrast_with_mean_subtraction(x, contrast).clamp(0, 1)
        elif op == 2:
            x = adjust_saturation(x, saturation).clamp(0, 1)
        elif op == 3:
            x = adjust_hue(x, 2 * math.pi * hue).clamp(0, 1)
    return x


def autocontrast(x: torch.Tensor) -> torch.Tensor:
    """Stretch each channel of each image to [0, 1]: (N, C, H, W)."""
    lo = x.amin((2, 3), keepdim=True)
    hi = x.amax((2, 3), keepdim=True)
    return torch.where(hi - lo > 1e-6, (x - lo) / (hi - lo).clamp_min(1e-6), x)


def randaug_op(x: torch.Tensor, op: str, magnitude: float) -> torch.Tensor:
    """One photometric RandAugment op.

    Args:
        x: (N, 3, H, W) in [0, 1].
        op: one of :data:`RANDAUG_OPS`.
        magnitude: signed strength in [-1, 1]; factor-style ops use ``1 + 0.9 * magnitude``.
    """
    _check_views(x)
    factor = 1 + 0.9 * magnitude
    if op == "identity":
        return x
    if op == "autocontrast":
        return autocontrast(x)
    if op == "equalize":
        return equalize(x)
    if op == "sharpness":
        return sharpness(x, factor)
    if op == "brightness":
        return (x * factor).clamp(0, 1)
    if op == "color":
        return adjust_saturation(x, factor).clamp(0, 1)
    if op == "contrast":
        return adjust_contrast_with_mean_subtraction(x, factor).clamp(0, 1)
    raise ValueError(f"unknown RandAugment op {op!r}; choose from {RANDAUG_OPS}")


def cutout(x: torch.Tensor, box: tuple[int, int, int, int], fill: str, rng: np.random.Generator | None = None,
           value: torch.Tensor | None = None) -> torch.Tensor:
    """Fill a box ``(y0, x0, h, w)`` of every view with ``fill`` (one of :data:`FILL_MODES`): (N, 3, H, W).

    ``colour`` and ``noise`` take their random values from ``value`` (:func:`fill_value`), or draw them from
    ``rng``.
    """
    _check_views(x)
    y0, x0, h, w = box
    x = x.clone()
    if fill not in FILL_MODES:
        raise ValueError(f"unknown fill {fill!r}; choose from {FILL_MODES}")
    if fill == "white":
        val = torch.ones(3, 1, 1)
    elif fill == "black":
        val = torch.zeros(3, 1, 1)
    elif fill == "grey":
        val = torch.full((3, 1, 1), 0.5)
    else:
        val = value if value is not None else fill_value(fill, box, rng)
    x[:, :, y0:y0 + h, x0:x0 + w] = val.to(x)
    return x


def photometric_plan(cfg: AugConfig, rng: np.random.Generator, hw: tuple[int, int], fill: str | None = None,
                     log: list[str] | None = None) -> list[tuple]:
    """Draw one sample's colour jitter, RandAugment and CutOut (the probabilities of ``cfg``) without applying them.

    The draws are the ones :func:`photometric` makes, in the same order, so applying the plan anywhere
    (:func:`apply_photometric`: in a loader worker, or per batch on the training device) gives the same image.

    Args:
        cfg: augmentation settings.
        rng: the sample's generator.
        hw: (H, W) of the views the plan will be applied to (CutOut's box is drawn in it).
        fill: the CutOut fill mode; drawn here when None.
        log: when given, the names of the ops drawn are appended (``jitter``, ``randaug a+b+c``, ``cutout fill``).

    Returns:
        The ops in order: ``("jitter", b, c, s, h, order)``, ``("randaug", op, magnitude)``, ``("cutout", box,
        fill, value)`` (``value``: the fill's colour or noise, a tensor, or None).
    """
    log = [] if log is None else log
    plan: list[tuple] = []
    if rng.random() < cfg.jitter:
        plan.append(("jitter", rng.uniform(*cfg.brightness), rng.uniform(*cfg.contrast), rng.uniform(*cfg.saturation),
                     rng.uniform(*cfg.hue), tuple(int(i) for i in rng.permutation(4))))
        log.append("jitter")
    if rng.random() < cfg.randaug:
        ops = [RANDAUG_OPS[i] for i in rng.choice(len(RANDAUG_OPS), size=cfg.randaug_ops, replace=True)]
        plan += [("randaug", op, rng.uniform(-1, 1)) for op in ops]
        log.append("randaug " + "+".join(ops))
    if rng.random() < cfg.cutout:
        H, W = hw
        h = max(1, int(H * rng.uniform(*cfg.cutout_frac)))
        w = max(1, int(W * rng.uniform(*cfg.cutout_frac)))
        box = (int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1)), h, w)
        fill = fill or FILL_MODES[rng.integers(len(FILL_MODES))]
        plan.append(("cutout", box, fill, fill_value(fill, box, rng)))
        log.append(f"cutout {fill}")
    return plan


def fill_value(fill: str, box: tuple[int, int, int, int], rng: np.random.Generator) -> torch.Tensor | None:
    """The random part of a CutOut fill: a colour (3, 1, 1) or noise (3, h, w); None for fixed fills."""
    if fill == "colour":
        return torch.from_numpy(rng.random((3, 1, 1), dtype=np.float32))
    if fill == "noise":
        return torch.from_numpy(rng.random((3, box[2], box[3]), dtype=np.float32))
    return None


def apply_photometric(x: torch.Tensor, plan: list[tuple]) -> torch.Tensor:
    """Apply a :func:`photometric_plan` to the (N, 3, H, W) views of one sample, on their device."""
    _check_views(x)
    for op in plan:
        if op[0] == "jitter":
            x = color_jitter(x, *op[1:])
        elif op[0] == "randaug":
            x = randaug_op(x, op[1], op[2])
        elif op[0] == "cutout":
            x = cutout(x, op[1], op[2], value=op[3])
        else:
            raise ValueError(f"unknown photometric op {op[0]!r}")
    return x


def apply_batch(batch: dict) -> dict:
    """Finish a batch whose photometric augmentations were deferred to the training device.

    A batch from a loader with ``defer_photometric`` carries ``aug_plan`` (one :func:`photometric_plan` per
    sample) instead of ``aug``, and 8-bit ``imgs``; this makes ``imgs`` float in [0, 1] and applies each plan to
    its sample's views where ``imgs`` lives, and returns the batch with ``aug``. Any other batch is returned as
    it is.
    """
    plans = batch.pop("aug_plan", None)
    if plans is None:
        return batch
    if batch["imgs"].dtype == torch.uint8:  # 8-bit from the workers: the float image, to the bit
        batch["imgs"] = batch["imgs"].float().div_(255)
    batch["aug"] = torch.stack([apply_photometric(x, plan) for x, plan in zip(batch["imgs"], plans)])
    return batch


def photometric(x: torch.Tensor, cfg: AugConfig, rng: np.random.Generator, fill: str | None = None,
                log: list[str] | None = None) -> torch.Tensor:
    """Colour jitter, RandAugment and CutOut with the probabilities of ``cfg``, identical on all N views.

    Args:
        x: (N, 3, H, W) in [0, 1].
        cfg: augmentation settings.
        rng: the sample's generator.
        fill: the CutOut fill mode (drawn per iteration by the caller); drawn here when None.
        log: when given, the names of the ops applied are appended (``jitter``, ``randaug a+b+c``, ``cutout fill``).
    """
    _check_views(x)
    return apply_photometric(x, photometric_plan(cfg, rng, tuple(x.shape[-2:]), fill, log))


# ------------------------------------------------------------------------------------------------ AR-Aug
# KBR's AR-Aug as the authors compute it (jspenmar/slowtv_monodepth, src/core/aspect_ratio.py:
# ``aspect_ratio_aug``, ``sample_crop``, ``sample_resize``), but planned before decoding so the crop is taken
# from the stored frame (src/datasets load SlowTV/Mannequin at 720x1280 and KITTI at 376x1242, cfg/kbr/default.yaml
# ``dataset.*.train.shape``) instead of from a copy already resized to the network size.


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


def crop_resize(images: torch.Tensor, K: torch.Tensor, box: tuple[float, float, int, int],
                size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop ``box`` (y0, x0, h, w; integer offsets) out of every image and resize it to ``size``; K follows.

    Args:
        images: (B, N, 3, H, W).
        K: (B, 3, 3) pixel intrinsics at (H, W).
        box: the crop.
        size: output (h, w).

    Returns:
        ((B, N, 3, h, w), (B, 3, 3)).
    """
    check_shape(images, "B N 3 H W", "images")
    check_shape(K, f"{images.shape[0]} 3 3", "K")
    y0, x0, h, w = (int(v) for v in box)
    B, N = images.shape[:2]
    crop = images[..., y0:y0 + h, x0:x0 + w].reshape(B * N, 3, h, w)
    out = F.interpolate(crop, size=size, mode="bilinear", align_corners=False, antialias=True)
    return out.reshape(B, N, 3, *size), box_intrinsics(K, box, size)


def box_intrinsics(K: torch.Tensor, box: tuple[float, float, float, float], size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics after cropping ``box`` (y0, x0, h, w) and resizing the crop to ``size`` (h, w): (*, 3, 3)."""
    y0, x0, h, w = box
    return scale_intrinsics(crop_intrinsics(K, x0, y0), size[1] / w, size[0] / h)
