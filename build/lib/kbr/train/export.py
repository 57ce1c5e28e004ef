"""Load a trained depth net for prediction: our ``train`` checkpoints and the authors' Lightning checkpoint.

:func:`is_kbr_checkpoint` detects a ``last.pt``/``best.pt`` and :func:`load_depth_net` loads its depth net as a
:class:`DisparityModel`; :func:`load_lightning_depth_net` does the same for the KBR authors' published
``kbr.ckpt`` (the key mapping is in ``train.checkpoints``). ``train`` knows nothing of ``eval``: ``eval.predict``
imports these and registers them as its ``kbr`` and ``lightning`` loaders, so ``kbr eval predict
runs/<name>/best.pt ...`` and ``kbr eval predict kbr.ckpt ...`` work. The detectors are cheap: they read the
checkpoint's small pickle record (not the tensors). Every file is unpickled with ``weights_only=True``
(``train.checkpoints.load_checkpoint``).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import torch
import torch.nn as nn

MARKER = b"kbr_format"


def is_kbr_checkpoint(path: str | Path) -> bool:
    """True for a checkpoint written by ``train`` (a torch zip whose record holds ``kbr_format``)."""
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            if any("/code/" in n for n in names):  # TorchScript
                return False
            pkl = [n for n in names if n.endswith("/data.pkl")]
            return bool(pkl) and MARKER in z.read(pkl[0])
    except (zipfile.BadZipFile, OSError, KeyError):
        return False


class DisparityModel(nn.Module):
    """(B, 3, H, W) in [0, 1] -> (B, 1, H, W) scaled disparity (1 / depth) at full resolution.

    Args:
        depth_net: a :class:`~train.models.DepthNet` (or any net with its outputs and depth range).
    """

    def __init__(self, depth_net: nn.Module):
        super().__init__()
        self.depth_net = depth_net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Full-resolution scaled disparity of images ``x`` (B, 3, H, W) in [0, 1]: (B, 1, H, W)."""
        from kbr.train.models.depth import disp_to_depth

        disp = self.depth_net(x)[0]
        return disp_to_depth(disp, self.depth_net.min_depth, self.depth_net.max_depth)[0]


def load_depth_net(path: str | Path, device: str = "cpu") -> DisparityModel:
    """The depth net of a ``last.pt``/``best.pt`` in eval mode, built with ``pretrained=False``.

    Args:
        path: the checkpoint.
        device: torch device to put the model on.

    Returns:
        The depth net wrapped as a :class:`DisparityModel`.

    Raises:
        ValueError: not a ``train`` checkpoint.
    """
    from kbr.train.checkpoints import load_checkpoint, load_depth_state
    from kbr.train.config import parse_config
    from kbr.train.models.factory import build_depth_net

    ck = load_checkpoint(path)
    if not isinstance(ck, dict) or "kbr_format" not in ck:
        raise ValueError(f"{path}: not a kbr train checkpoint")
    net = build_depth_net(parse_config(ck["config"], f"{path}: its config").model.depth, pretrained=False)
    load_depth_state(net, ck["model"]["depth"], path)
    return DisparityModel(net).to(device).eval()


def load_lightning_depth_net(path: str | Path, device: str = "cpu") -> DisparityModel:
    """The depth net of the KBR authors' Lightning checkpoint (``kbr.ckpt``) in eval mode, built ``pretrained=False``.

    It predicts what the authors' ``BenchmarkPredictor`` does: the scale-0 sigmoid disparity mapped to depth
    range (0.1, 100) (slowtv_monodepth ``src/core/predictors.py`` ``postprocess``), an affine map of what their
    ``api/quickstart/run.py`` saves (the sigmoid itself), from ImageNet-standardised images.

    Args:
        path: the ``.ckpt``.
        device: torch device to put the model on.

    Returns:
        The depth net wrapped as a :class:`DisparityModel`.

    Raises:
        ValueError: not a usable Lightning checkpoint (see ``train.checkpoints.build_lightning_depth_net``).
    """
    from kbr.train.checkpoints import build_lightning_depth_net, load_checkpoint

    net, _ = build_lightning_depth_net(load_checkpoint(path), path)
    return DisparityModel(net).to(device).eval()
