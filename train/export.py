"""Load a trained depth net from a ``train`` checkpoint, and plug that loader into ``eval``'s registry.

``eval.predict`` only needs one call::

    from train.export import register_eval_loader; register_eval_loader()

after which ``kbr eval predict runs/<name>/best.pt ...`` works. The detector is cheap: it reads the
checkpoint's small pickle record (not the tensors) and looks for the ``kbr_format`` key.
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
    """(B, 3, H, W) in [0, 1] -> (B, 1, H, W) scaled disparity (1 / depth) at full resolution."""

    def __init__(self, depth_net: nn.Module):
        super().__init__()
        self.depth_net = depth_net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from train.models import disp_to_depth

        disp = self.depth_net(x)[0]
        return disp_to_depth(disp, self.depth_net.min_depth, self.depth_net.max_depth)[0]


def load_depth_net(path: str | Path, device: str = "cpu") -> DisparityModel:
    """The depth net of a ``last.pt``/``best.pt`` in eval mode, built with ``pretrained=False``.

    Raises:
        ValueError: not a ``train`` checkpoint.
    """
    from train.models import create_depth_net

    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or "kbr_format" not in ck:
        raise ValueError(f"{path}: not a kbr train checkpoint")
    d = ck["config"]["model"]["depth"]
    net = create_depth_net(d["encoder"], d.get("decoder", "dispnet"), False, img_size=d.get("img_size"),
                           min_depth=d.get("min_depth", 0.1), max_depth=d.get("max_depth", 100.0))
    net.load_state_dict(ck["model"]["depth"])
    return DisparityModel(net).to(device).eval()


def register_eval_loader() -> None:
    """Register ``kbr`` checkpoints with ``eval.predict`` (tried before TorchScript)."""
    from eval.predict import register_loader

    register_loader("kbr", is_kbr_checkpoint, load_depth_net, first=True)
