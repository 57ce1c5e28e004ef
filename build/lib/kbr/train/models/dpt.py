"""DPT with a ViT or BEiT encoder (KBR++'s depth net): the encoder's tokens reassembled into 4 maps, then fused.

Any timm ViT or BEiT is a DPT encoder (:class:`ViTEncoder`, any multiple-of-16 input); BEiT's relative-position
tables are resampled to the input's token grid (:func:`interpolate_rel_pos_bias`).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from kbr.train.checks import check_shape
from kbr.train.config import ConfigError
from kbr.train.models.encoders import N_SCALES, check_encoder


def dpt_hooks(depth: int) -> tuple[int, int, int, int]:
    """The 4 blocks DPT reads from a ViT of ``depth`` blocks (zero-based): evenly spaced, ending at the last.

    24 blocks (BEiT-L, ViT-L) -> (5, 11, 17, 23); 12 blocks (BEiT-B, ViT-B) -> (2, 5, 8, 11): the hooks of the
    authors' ``api/quickstart/networks/backbones/dpt.py`` (``DptEncoder``).
    """
    if depth < 4:
        raise ValueError(f"DPT reads 4 blocks, the encoder has {depth}")
    return tuple((i + 1) * depth // 4 - 1 for i in range(4))


# Embedding width -> channels of the 4 reassembled maps: the authors' `_make_beit_backbone` calls
# (api/quickstart/networks/backbones/beit.py): BEiT-L [256, 512, 1024, 1024], BEiT-B [96, 192, 384, 768].
_DPT_CHANNELS = {1024: (256, 512, 1024, 1024), 768: (96, 192, 384, 768)}


def interpolate_rel_pos_bias(table: torch.Tensor, window: tuple[int, int], grid: tuple[int, int],
                             index: torch.Tensor | None = None) -> torch.Tensor:
    """A BEiT relative-position table, built for a ``window`` token grid, as the attention bias of ``grid``.

    The ``(2Wh-1) x (2Ww-1)`` offsets are resized bilinearly to ``(2h-1) x (2w-1)`` (the 3 class-token entries
    are kept), as the authors' ``_get_rel_pos_bias`` (``api/quickstart/networks/backbones/beit.py``, from
    MiDaS); differentiable, so the stored table keeps training. Their reshape reads the table as
    (width, height), which is the same for their square 384x384 tables; here the layout of timm's
    ``gen_relative_position_index`` (height-major) is used, right for any table.

    Args:
        table: (num_relative_distance, heads) with ``num_relative_distance = (2Wh-1)(2Ww-1) + 3``.
        window: (Wh, Ww) the table was built for.
        grid: (h, w) token grid of the input.
        index: ``gen_relative_position_index(grid)`` if the caller caches it.

    Returns:
        (1, heads, h*w + 1, h*w + 1) bias added to the attention logits.
    """
    from timm.models.beit import gen_relative_position_index

    (h0, w0), (h, w) = window, grid
    heads = table.shape[1]
    check_shape(table, f"{(2 * h0 - 1) * (2 * w0 - 1) + 3} {heads}", "relative_position_bias_table")
    if (h, w) != (h0, w0):
        sub = table[:-3].reshape(2 * h0 - 1, 2 * w0 - 1, heads).permute(2, 0, 1).unsqueeze(0)
        sub = F.interpolate(sub, size=(2 * h - 1, 2 * w - 1), mode="bilinear", align_corners=False)
        table = torch.cat([sub[0].permute(1, 2, 0).reshape(-1, heads), table[-3:]])
    if index is None:
        index = gen_relative_position_index((h, w), device=table.device)
    n = h * w + 1
    return table[index.view(-1)].view(n, n, heads).permute(2, 0, 1).unsqueeze(0)


class ViTEncoder(nn.Module):
    """A timm ViT or BEiT as DPT's encoder: 4 blocks' tokens -> readout -> maps at strides p/4, p/2, p, 2p.

    Any input whose sides are multiples of the patch size ``p`` works. BEiT's relative-position tables are
    interpolated to the input's token grid at every forward pass (the authors' ``beit.py``; timm's BEiT has no
    dynamic size); other ViTs use timm's ``dynamic_img_size``. The readout and reassemble layers are those of the
    authors' ``make_backbone_default`` (``api/quickstart/networks/backbones/utils.py``): the class token is
    concatenated to every patch token and projected back (``project``, their ``DptEncoder`` default) or dropped
    (``ignore``); then a 1x1 conv to the level's channels and a 4x4/s4 or 2x2/s2 transposed conv, nothing, or a
    3x3/s2 conv. As in the authors' ``DptEncoder``, these layers belong to the encoder (so to its learning rate).
    Unused parts of the timm model (blocks after the last hook, final norm, head) are removed, so every
    parameter gets a gradient (DDP needs no ``find_unused_parameters``).

    Args:
        name: timm model name (``beit_large_patch16_384``, ``vit_base_patch16_384``, ...).
        pretrained: where the weights come from (``train.models.weights``).
        img_size: size the timm model is built for (its tables or position embeddings); None: timm's default
            (the authors build BEiT at its native size and interpolate from there).
        hooks: the 4 blocks to read (zero-based); None: :func:`dpt_hooks`.
        readout: ``project`` or ``ignore``.
        **timm_kwargs: more arguments of ``timm.create_model`` (``depth``, ``embed_dim``: small test models).
    """

    def __init__(self, name: str, pretrained: bool | str = False, img_size: tuple[int, int] | None = None,
                 hooks: tuple[int, ...] | None = None, readout: str = "project", **timm_kwargs):
        super().__init__()
        import timm
        from timm.models.beit import Beit

        from kbr.train.models.weights import timm_args

        check_encoder(name)
        if readout not in ("project", "ignore"):
            raise ConfigError(f"readout must be 'project' or 'ignore', got {readout!r}")
        kw = {"num_classes": 0, **timm_kwargs}
        if img_size is not None:
            kw["img_size"] = tuple(img_size)
        model_name, weights = timm_args(name, pretrained)
        try:
            model = timm.create_model(model_name, dynamic_img_size=True, **weights, **kw)
        except TypeError:  # BEiT (and non-ViT models) take no dynamic_img_size
            model = timm.create_model(model_name, **weights, **kw)
        self.beit = isinstance(model, Beit)
        blocks, embed = getattr(model, "blocks", None), getattr(model, "patch_embed", None)
        if blocks is None or embed is None or not hasattr(model, "forward_intermediates") or (
                not self.beit and not getattr(model, "dynamic_img_size", False)):
            raise ConfigError(f"dpt expects a ViT-like timm encoder (patch embedding + blocks, any input size); "
                              f"{name!r} is not one")
        self.hooks = tuple(dpt_hooks(len(blocks)) if hooks is None else hooks)
        if len(self.hooks) != 4 or sorted(set(self.hooks)) != list(self.hooks) or not (
                0 <= self.hooks[0] and self.hooks[-1] < len(blocks)):
            raise ConfigError(f"hooks must be 4 increasing block indices below {len(blocks)}, got {self.hooks}")
        model.prune_intermediate_layers(list(self.hooks), prune_norm=True, prune_head=True)
        self.patch = int(embed.patch_size[0])
        if tuple(embed.patch_size) != (self.patch, self.patch):
            raise ConfigError(f"dpt expects square patches, {name!r} has {tuple(embed.patch_size)}")
        if self.beit:
            if model.pos_embed is not None or model.rel_pos_bias is not None:
                raise ConfigError(f"{name!r}: only BEiTs with per-block relative-position tables are supported")
            embed.strict_img_size = False  # any multiple of the patch size (checked in forward)
            self.window = tuple(embed.grid_size)
            # The tables move here: the blocks then take the interpolated bias as their `shared_rel_pos_bias`.
            tables = []
            for blk in model.blocks:
                tables.append(blk.attn.relative_position_bias_table)
                del blk.attn.relative_position_bias_table
                blk.attn.relative_position_bias_table = None
            self.relative_position_bias_tables = nn.ParameterList(tables)
            self._index: dict = {}
        self.model = model
        self.pretrained_cfg = dict(getattr(model, "pretrained_cfg", None) or {})
        C = model.embed_dim
        self.channels = list(_DPT_CHANNELS.get(C, (C // 8, C // 4, C // 2, C)))
        self.reductions = [self.patch // 4, self.patch // 2, self.patch, 2 * self.patch]
        self.readout = readout
        self.project = nn.ModuleList(nn.Sequential(nn.Linear(2 * C, C), nn.GELU()) for _ in range(4)) \
            if readout == "project" else None
        c0, c1, c2, c3 = self.channels
        self.reassemble = nn.ModuleList([
            nn.Sequential(nn.Conv2d(C, c0, 1), nn.ConvTranspose2d(c0, c0, 4, stride=4)),
            nn.Sequential(nn.Conv2d(C, c1, 1), nn.ConvTranspose2d(c1, c1, 2, stride=2)),
            nn.Sequential(nn.Conv2d(C, c2, 1)),
            nn.Sequential(nn.Conv2d(C, c3, 1), nn.Conv2d(c3, c3, 3, stride=2, padding=1)),
        ])

    def _bias(self, table: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        from timm.models.beit import gen_relative_position_index

        key = (grid, table.device)
        if key not in self._index:
            if len(self._index) >= 32:  # AR-Aug makes a few dozen shapes; ~7 MB each at 24x40 tokens
                self._index.pop(next(iter(self._index)))
            self._index[key] = gen_relative_position_index(grid, device=table.device)
        return interpolate_rel_pos_bias(table, self.window, grid, self._index[key])

    def _beit_tokens(self, x: torch.Tensor, grid: tuple[int, int]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        m = self.model
        t = m.patch_embed(x)
        t = m.pos_drop(torch.cat([m.cls_token.expand(t.shape[0], -1, -1), t], 1))
        out = []
        for i, (blk, table) in enumerate(zip(m.blocks, self.relative_position_bias_tables)):
            t = blk(t, shared_rel_pos_bias=self._bias(table, grid).to(t.dtype))
            if i in self.hooks:
                out.append((t[:, 1:].transpose(1, 2).reshape(t.shape[0], -1, *grid), t[:, :1]))
        return out

    def tokens(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The outputs of the hooked blocks (before readout).

        Args:
            x: (B, 3, H, W) normalised images, H and W multiples of the patch size.

        Returns:
            Per hook: (patch tokens as a map (B, C, H/p, W/p), prefix tokens (B, n, C), the class token first).
        """
        check_shape(x, "B 3 H W", "images")
        H, W = x.shape[-2:]
        if H % self.patch or W % self.patch:
            raise ValueError(f"dpt input {H}x{W}: sides must be multiples of the patch size {self.patch}")
        if self.beit:
            return self._beit_tokens(x, (H // self.patch, W // self.patch))
        return self.model.forward_intermediates(x, indices=list(self.hooks), return_prefix_tokens=True, norm=False,
                                                intermediates_only=True)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, H, W), H and W multiples of the patch size -> 4 maps (B, channels[i], H / reductions[i], ...)."""
        out = []
        for i, (fmap, prefix) in enumerate(self.tokens(x)):
            B, _, h, w = fmap.shape
            if self.project is not None:
                seq = fmap.flatten(2).transpose(1, 2)  # (B, N, C)
                seq = self.project[i](torch.cat([seq, prefix[:, :1].expand_as(seq)], -1))
                fmap = seq.transpose(1, 2).reshape(B, -1, h, w)
            out.append(self.reassemble[i](fmap))
        return out


class _ResidualConv(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.c2(F.relu(self.c1(F.relu(x))))


class _Fusion(nn.Module):
    """The authors' ``FeatureFusionBlock`` (``api/quickstart/networks/decoders/dpt.py``).

    The deepest block has no skip input, so it is built without the skip's residual unit (the authors build one
    and never call it: the parameter that never gets a gradient under DDP).
    """

    def __init__(self, ch: int, skip: bool):
        super().__init__()
        self.res1 = _ResidualConv(ch) if skip else None
        self.res2 = _ResidualConv(ch)
        self.out = nn.Conv2d(ch, ch, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None,
                size: tuple[int, int] | None = None) -> torch.Tensor:
        if (skip is None) != (self.res1 is None):
            raise ValueError("a fusion block built with a skip input takes one, and only then")
        if skip is not None:
            x = x + self.res1(skip)
        x = self.res2(x)
        kw = {"size": size} if size is not None else {"scale_factor": 2}
        return self.out(F.interpolate(x, **kw, mode="bilinear", align_corners=True))


def _dpt_head(ch: int) -> nn.Sequential:
    # The authors' DptDecoder._make_head (api/quickstart/networks/decoders/dpt.py), sigmoid output.
    return nn.Sequential(nn.Conv2d(ch, ch // 2, 3, padding=1),
                         nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
                         nn.Conv2d(ch // 2, 32, 3, padding=1), nn.ReLU(True), nn.Conv2d(32, 1, 1), nn.Sigmoid())


class DPTDecoder(nn.Module):
    """The authors' DPT decoder (``api/quickstart/networks/decoders/dpt.py``, from MiDaS).

    Each of the 4 encoder maps (strides 4, 8, 16, 32 for patch 16) goes through a 3x3 conv (no bias) to
    ``features`` channels; fusion blocks go coarse to fine, each upsampling x2 (bilinear, align_corners=True)
    to the next finer map's size (x2 exactly on even token grids, as the authors' AR-Aug makes; the size also
    covers odd grids); a head per scale (3x3 conv, x2, 3x3 conv, ReLU, 1x1 conv, sigmoid) on fusion block ``s``
    gives the disparity at stride ``2^s``.

    Args:
        channels: the 4 encoder maps' channels, fine to coarse.
        features: decoder width (256).
        n_scales: disparity outputs (strides 1, 2, 4, 8; at most 4).
    """

    def __init__(self, channels: list[int], features: int = 256, n_scales: int = N_SCALES):
        super().__init__()
        if len(channels) != 4:
            raise ValueError(f"DPT needs 4 feature maps, got {len(channels)}")
        if not 1 <= n_scales <= 4:
            raise ValueError(f"DPT gives 1 to 4 scales, got {n_scales}")
        self.layers = nn.ModuleList(nn.Conv2d(c, features, 3, padding=1, bias=False) for c in channels)
        self.fusion = nn.ModuleList(_Fusion(features, skip=i < 3) for i in range(4))
        self.heads = nn.ModuleList(_dpt_head(features) for _ in range(n_scales))
        self.n_scales = n_scales

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """4 maps (fine to coarse) -> ``n_scales`` sigmoid disparities (strides 1, 2, 4, 8 of a patch-16 input)."""
        maps = [conv(f) for conv, f in zip(self.layers, feats)]
        x, out = maps[3], {}
        for i in (3, 2, 1, 0):
            x = self.fusion[i](x, maps[i] if i < 3 else None, size=tuple(maps[i - 1].shape[-2:]) if i else None)
            if i < self.n_scales:
                out[i] = self.heads[i](x)
        return [out[s] for s in range(self.n_scales)]
