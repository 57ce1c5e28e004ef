"""Collapse detection: warnings for runs whose loss goes down while the depth net learns nothing.

Two failures of self-supervised depth training leave the loss curve looking healthy (issue 16):

- **constant depth**: every pixel predicts the same disparity (typically the sigmoid saturated at the maximum
  disparity, where no gradient flows back); the pose net then explains the motion with a fronto-parallel plane.
  :func:`disparity_spread` measures it on a validation batch: the relative spread (std / mean over every pixel of
  every image) of the predicted disparity, 0 for a collapsed net. Ground-truth disparity of real scenes spreads by
  0.3 or more; a trained net on the bundled rendered scenes by 0.2 or more.
- **automasking everywhere**: the un-warped supports match the target better than every warp at most pixels (a
  camera that barely moves, or warps that went wrong), so most pixels train nothing. ``log.jsonl``'s
  ``automask`` is the share of pixels a warped support wins (the pixels that train); the masked share is
  ``1 - automask``.

:class:`CollapseMonitor` turns both into warnings: the trainer feeds it every step's ``automask`` and every
validation's spread, writes each warning to ``log.jsonl`` as a ``warning`` record, prints it, and lists the
warnings in the summary ``fit`` returns.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import torch

from kbr.train.checks import check_shape
from kbr.train.models.depth import disp_to_depth

MIN_SPREAD = 0.01
MAX_MASKED = 0.8
WINDOW = 50
PATIENCE = 2


def disparity_spread(disp: torch.Tensor) -> float:
    """Relative spread of a batch of disparities: std / mean over every pixel of every image.

    Scale-invariant (depth from monocular video has no scale). 0 for a constant prediction.

    Args:
        disp: (B, 1, H, W) positive (scaled) disparity.

    Returns:
        The spread (0 when the mean is not positive).
    """
    check_shape(disp, "B 1 H W", "disp")
    d = disp.detach().double()
    mean = float(d.mean())
    return float(d.std(unbiased=False)) / mean if mean > 0 else 0.0


@dataclass
class CollapseMonitor:
    """Watches a run for a collapsed depth net (see the module docstring).

    Args:
        min_spread: warn when a validation batch's :func:`disparity_spread` is below this.
        max_masked: warn when the share of pixels the automask removes (``1 - automask``), averaged over the
            last ``window`` steps, is above this.
        window: steps the masked share is averaged over (no warning before that many steps).
        patience: validations in a row below ``min_spread`` before the warning. A healthy net from random
            weights can dip below it at its first validation (0.007-0.0095 at step 50 in `tiny` runs that
            then learned; issue 16) and the next one tells it from a collapsed net (0 to 0.004).

        hint: appended to the constant-depth warning (the trainer's: what in this run's start can cause it).

    Attributes:
        warnings: every warning raised, as ``{"step", "warning", "value", "message"}`` (at most one per kind
            while the condition lasts; a new one when it comes back after clearing).
    """

    min_spread: float = MIN_SPREAD
    max_masked: float = MAX_MASKED
    window: int = WINDOW
    patience: int = PATIENCE
    hint: str = ""
    warnings: list[dict] = field(default_factory=list)

    def __post_init__(self):
        self._masked: deque[float] = deque(maxlen=self.window)
        self._active: set[str] = set()
        self._low = 0

    def _raise(self, kind: str, on: bool, step: int, value: float, message: str) -> dict | None:
        if not on:
            self._active.discard(kind)
            return None
        if kind in self._active:
            return None
        self._active.add(kind)
        rec = {"step": int(step), "warning": kind, "value": round(float(value), 6), "message": message}
        self.warnings.append(rec)
        return rec

    def train_step(self, step: int, automask: float | None) -> dict | None:
        """Feed one step's ``automask`` stat (share of pixels a warped support won); returns a new warning or None."""
        if automask is None:
            return None
        self._masked.append(1.0 - float(automask))
        if len(self._masked) < self.window:
            return None
        masked = sum(self._masked) / len(self._masked)
        return self._raise("automask", masked > self.max_masked, step, masked,
                           f"step {step}: the automask removed {masked:.0%} of the pixels over the last "
                           f"{self.window} steps (above {self.max_masked:.0%}): the un-warped supports match "
                           f"better than the warps, so little trains (a camera that barely moves, or warps "
                           f"that went wrong)")

    def validation(self, step: int, spread: float | None) -> dict | None:
        """Feed a validation batch's :func:`disparity_spread`; returns a new warning or None."""
        if spread is None:
            return None
        self._low = self._low + 1 if spread < self.min_spread else 0
        return self._raise("constant_depth", self._low >= self.patience, step, spread,
                           f"step {step}: predicted disparity spreads by {spread:.2g} (std / mean) over a "
                           f"validation batch (below {self.min_spread:g}): the depth net predicts a constant "
                           f"depth (collapsed), whatever the loss does{self.hint}")

    def summary(self) -> list[str]:
        """The warnings' messages, in the order they were raised."""
        return [w["message"] for w in self.warnings]


@torch.no_grad()
def validation_spread(depth_net: torch.nn.Module, images: torch.Tensor, min_depth: float,
                      max_depth: float) -> float:
    """:func:`disparity_spread` of the depth net's full-resolution disparity on a batch of images.

    Args:
        depth_net: (B, 3, H, W) in [0, 1] -> list of sigmoid disparities, full resolution first.
        images: (B, 3, H, W) network inputs in [0, 1].
        min_depth: depth of sigmoid 1.
        max_depth: depth of sigmoid 0.

    Returns:
        The spread of the scaled disparity ``1/max + (1/min - 1/max) * sigmoid``.
    """
    check_shape(images, "B 3 H W", "images")
    was = depth_net.training
    depth_net.eval()
    sig = depth_net(images)[0].float()
    depth_net.train(was)
    return disparity_spread(disp_to_depth(sig, min_depth, max_depth)[0])

