"""The depth net: a timm encoder with a DispNet (Monodepth2-style) decoder, or DPT (``train.models.dpt``).

Depth nets return sigmoid disparities at 4 scales (full, 1/2, 1/4, 1/8 resolution), mapped to depth in
``[min_depth, max_depth]`` by :func:`disp_to_depth` (and back by :func:`depth_to_disp`).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from kbr.train.checks import check_shape
from kbr.train.config import DepthConfig
from kbr.train.models.dpt import DPTDecoder, ViTEncoder
from kbr.train.models.encoders import IMAGENET_MEAN, IMAGENET_STD, N_SCALES, timm_encoder
from kbr.train.sections import default_of


def disp_to_depth(disp: torch.Tensor, min_depth: float = default_of(DepthConfig, "min_depth"),
                  max_depth: float = default_of(DepthConfig, "max_depth")) -> tuple[torch.Tensor, torch.Tensor]:
    """Sigmoid disparity in [0, 1] to (scaled disparity, depth in [min_depth, max_depth]); any shape."""
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    lo, hi = 1 / max_depth, 1 / min_depth
    scaled = lo + (hi - lo) * disp
    return scaled, 1 / scaled



def depth_to_disp(depth: torch.Tensor, min_depth: float = default_of(DepthConfig, "min_depth"),
                  max_depth: float = default_of(DepthConfig, "max_depth")) -> torch.Tensor:
    """The sigmoid disparity in [0, 1] of a depth in [min_depth, max_depth]: the inverse of :func:`disp_to_depth`."""
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    lo, hi = 1 / max_depth, 1 / min_depth
    return (1 / depth - lo) / (hi - lo)


class ConvBlock(nn.Module):
    """3x3 conv (reflection padding; replication on 1-pixel maps) + ELU, as in Monodepth2."""

    def __init__(self, cin: int, cout: int, act: bool = True):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3)
        self.act = nn.ELU(inplace=True) if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, cin, H, W) -> (B, cout, H, W)."""
        mode = "reflect" if min(x.shape[-2:]) > 1 else "replicate"
        return self.act(self.conv(F.pad(x, (1, 1, 1, 1), mode=mode)))


class DispNetDecoder(nn.Module):
    """Monodepth2's decoder generalised to any feature pyramid.

    It upsamples x2 per level down to stride 1, concatenating the encoder feature of matching stride where
    there is one.

    Args:
        channels: encoder channels, shallow to deep.
        reductions: encoder strides, shallow to deep (powers of 2).
        n_scales: disparity outputs (strides 1, 2, 4, ...).
    """

    def __init__(self, channels: list[int], reductions: list[int], n_scales: int = N_SCALES):
        super().__init__()
        self.reductions = list(reductions)
        levels = int(round(math.log2(max(reductions))))
        self.strides = [2**i for i in range(levels - 1, -1, -1)]  # output stride of each decoder level
        widths = {2**i: w for i, w in enumerate((16, 32, 64, 128, 256, 256, 256))}
        cin = channels[-1]
        self.up, self.fuse, self.heads = nn.ModuleList(), nn.ModuleList(), nn.ModuleDict()
        for s in self.strides:
            w = widths[s]
            self.up.append(ConvBlock(cin, w))
            skip = channels[self.reductions.index(s)] if s in self.reductions else 0
            self.fuse.append(ConvBlock(w + skip, w))
            if s < 2**n_scales:
                self.heads[str(s)] = ConvBlock(w, 1, act=False)
            cin = w
        self.n_scales = n_scales

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """Encoder features (shallow to deep) -> ``n_scales`` sigmoid disparities (strides 1, 2, 4, ...)."""
        by_stride = dict(zip(self.reductions, feats))
        x, out = feats[-1], {}
        for s, up, fuse in zip(self.strides, self.up, self.fuse):
            x = F.interpolate(up(x), scale_factor=2, mode="nearest")
            if s in by_stride:
                skip = by_stride[s]
                if skip.shape[-2:] != x.shape[-2:]:  # odd input sizes
                    x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
                x = torch.cat([x, skip], 1)
            x = fuse(x)
            if str(s) in self.heads:
                out[s] = torch.sigmoid(self.heads[str(s)](x))
        return [out[2**i] for i in range(self.n_scales)]


class DepthNet(nn.Module):
    """timm encoder + decoder: (B, 3, H, W) in [0, 1] -> list of (B, 1, H/2^s, W/2^s) sigmoid disparity.

    Args:
        encoder: timm model name.
        decoder: ``dispnet`` or ``dpt`` (ViT/BEiT encoders).
        pretrained: where the encoder's weights come from (``train.models.weights``: false, true, a timm tag,
            a path).
        img_size: ``dpt`` only: the size the ViT/BEiT is built for (None: timm's default, the native size of
            its weights). Inputs of any multiple of the patch size work whatever it is (see :class:`ViTEncoder`).
        min_depth: depth of disparity 1.
        max_depth: depth of disparity 0.
        hooks: ``dpt`` only: the 4 blocks read (None: :func:`dpt_hooks`, the authors' choice).
        readout: ``dpt`` only: ``project`` (the authors') or ``ignore``.
    """

    def __init__(self, encoder: str = "convnext_base", decoder: str = default_of(DepthConfig, "decoder"),
                 pretrained: bool | str = False, img_size: tuple[int, int] | None = default_of(DepthConfig, "img_size"),
                 min_depth: float = default_of(DepthConfig, "min_depth"),
                 max_depth: float = default_of(DepthConfig, "max_depth"), hooks: tuple[int, ...] | None = None,
                 readout: str = "project"):
        super().__init__()
        self.min_depth, self.max_depth = min_depth, max_depth
        self.decoder_name = decoder
        if decoder == "dispnet":
            self.encoder = timm_encoder(encoder, pretrained)
            info = self.encoder.feature_info
            self.decoder = DispNetDecoder(info.channels(), info.reduction())
        elif decoder == "dpt":
            self.encoder = ViTEncoder(encoder, pretrained, img_size=img_size, hooks=hooks, readout=readout)
            self.decoder = DPTDecoder(self.encoder.channels)
        else:
            raise ValueError(f"decoder must be 'dispnet' or 'dpt', got {decoder!r}")
        # ImageNet standardisation for every encoder as the authors', applied inside: callers pass [0, 1] images.
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, H, W) in [0, 1] -> list of (B, 1, ceil(H / 2^s), ceil(W / 2^s)) sigmoid disparity."""
        check_shape(x, "B 3 H W", "images")
        H, W = x.shape[-2:]
        x = (x - self.mean) / self.std
        disps = self.decoder(self.encoder(x))
        out = []
        for s, d in enumerate(disps):
            size = (math.ceil(H / 2**s), math.ceil(W / 2**s))
            out.append(d if d.shape[-2:] == size else F.interpolate(d, size=size, mode="bilinear",
                                                                     align_corners=False))
        return out
