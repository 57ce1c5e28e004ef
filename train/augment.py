"""Photometric augmentations: colour jitter, photometric RandAugment and CutOut.

The batch-level aspect-ratio augmentation (AR-Aug) is ``train.araug``; ``AugConfig`` (``train.sections``) holds the
switches of both.

Photometric ops take the stacked views of one sample, (N, 3, H, W) in [0, 1], so the target and its supports
get the same parameters; all randomness comes from a ``numpy.random.Generator`` passed in, so a sample is a
pure function of its seed (exact resumption, deterministic workers). The loss is computed on the un-augmented
views; only flips and AR-Aug (geometric) touch those, and they update K.
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.augmentation import ColorJiggle
from kornia.enhance import adjust_contrast_with_mean_subtraction, adjust_saturation, equalize, sharpness

from kbr.train.checks import check_shape
from kbr.train.config import AugConfig

RANDAUG_OPS = ("identity", "autocontrast", "equalize", "sharpness", "brightness", "color", "contrast")
# aug.randaug_policy=authors: the nearest RandAugment the authors wrote (jspenmar/monodepth_benchmark
# src/utils/autoaugment.py, torchvision's with the geometric ops removed): these 9 ops, drawn with replacement, at
# magnitude bin 9 of 31: factor ops 1 +- linspace(0, 0.9, 31)[9] = 1 +- 0.27, Posterize to 7 bits, Solarize
# above linspace(255, 0, 31)[9] = 178.5 of 255.
AUTHORS_RANDAUG_OPS = ("identity", "brightness", "color", "contrast", "sharpness", "posterize", "solarize",
                       "autocontrast", "equalize")
AUTHORS_MAGNITUDE = 0.27 / 0.9  # our signed magnitude whose factor 1 + 0.9 m is theirs, 1 +- 0.27
POSTERIZE_BITS = 7  # 8 - round(9 / ((31 - 1) / 4))
SOLARIZE_AT = 178.5 / 255
FILL_MODES = ("white", "black", "grey", "colour", "noise")


def _check_views(x: torch.Tensor) -> None:
    check_shape(x, "N 3 H W", "views")


_JIGGLE = ColorJiggle(p=1.0)  # the authors' jitter (src/datasets/base_mde.py): kornia's ColorJiggle


def color_jitter(x: torch.Tensor, brightness: float, contrast: float, saturation: float, hue: float,
                 order: tuple[int, ...] = (0, 1, 2, 3)) -> torch.Tensor:
    """The authors' colour jitter with given factors: kornia's ``ColorJiggle`` replayed with these parameters.

    ``ColorJiggle`` (slowtv_monodepth ``src/datasets/base_mde.py``) adds ``brightness - 1`` and scales the
    contrast without subtracting the mean (kornia's ``ColorJitter`` would multiply the brightness and centre the
    contrast, torchvision's formulas): brightness 1.2 on a pixel of 0.2 gives 0.4. The parameters are passed in
    (``params=``), not drawn by kornia, so the loader and the device apply the same draws and torch's generator
    is never touched.

    Args:
        x: (N, 3, H, W) in [0, 1]; every view gets the same factors.
        brightness: brightness factor (1 = unchanged; ``brightness - 1`` is added).
        contrast: contrast factor (1 = unchanged; the image is multiplied by it).
        saturation: saturation factor (1 = unchanged).
        hue: shift as a fraction of a turn, in [-0.5, 0.5].
        order: order of the four ops (0 brightness, 1 contrast, 2 saturation, 3 hue).

    Returns:
        (N, 3, H, W) in [0, 1].
    """
    _check_views(x)
    n = x.shape[0]

    def factor(v: float) -> torch.Tensor:
        return torch.full((n,), float(v), dtype=x.dtype, device=x.device)  # on the views' device (CUDA batches)

    params = {"batch_prob": torch.ones(n, dtype=torch.bool, device=x.device), "brightness_factor": factor(brightness),
              "contrast_factor": factor(contrast), "saturation_factor": factor(saturation),
              "hue_factor": factor(hue), "order": torch.tensor(order), "forward_input_shape": torch.tensor(x.shape)}
    return _JIGGLE(x, params=params)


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
        magnitude: signed strength in [-1, 1]; factor-style ops use ``1 + 0.9 * magnitude``. ``posterize``
            (to :data:`POSTERIZE_BITS` bits) and ``solarize`` (above :data:`SOLARIZE_AT`), the authors' policy's
            own ops, have their fixed strength and ignore it.
    """
    _check_views(x)
    factor = 1 + 0.9 * magnitude
    if op == "identity":
        return x
    if op == "posterize":  # torchvision's on 8-bit pixels: keep the top bits
        mask = 0xFF ^ ((1 << (8 - POSTERIZE_BITS)) - 1)
        return ((x * 255).round().to(torch.uint8) & mask).to(x.dtype) / 255
    if op == "solarize":
        return torch.where(x >= SOLARIZE_AT, 1 - x, x)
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
    raise ValueError(f"unknown RandAugment op {op!r}; choose from {AUTHORS_RANDAUG_OPS}")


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
        if cfg.randaug_policy == "authors":  # with replacement from 9, at one magnitude with a random sign
            ops = [AUTHORS_RANDAUG_OPS[i] for i in rng.integers(len(AUTHORS_RANDAUG_OPS), size=cfg.randaug_ops)]
            signs = rng.integers(2, size=len(ops))
            plan += [("randaug", op, AUTHORS_MAGNITUDE * (1 - 2 * int(sg))) for op, sg in zip(ops, signs)]
        else:  # a random subset of randaug_ops ops, each once (KBR++: "a random subset of three")
            ops = [RANDAUG_OPS[i] for i in rng.choice(len(RANDAUG_OPS), size=cfg.randaug_ops, replace=False)]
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


def batch_fill(batch_seed: int) -> str:
    """The CutOut fill mode of a batch, drawn from its seed: one fill each iteration (KBR++), the same on resume."""
    return FILL_MODES[int(np.random.default_rng([int(batch_seed), 11]).integers(len(FILL_MODES)))]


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
