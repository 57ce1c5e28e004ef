"""Depth and pose networks: timm encoders, a DispNet (Monodepth2-style) or DPT decoder, learned intrinsics.

``create_depth_net(encoder, decoder)`` and ``create_pose_net(encoder)`` are the factories by arguments;
:func:`build_depth_net` and :func:`build_pose_net` build from a config section (``model.depth``,
``model.pose``), the one way the objective and checkpoint loading make them. Any timm model that supports
``features_only=True`` is a DispNet or pose encoder; a timm ViT or BEiT is a DPT encoder (:class:`ViTEncoder`,
any multiple-of-16 input). Depth nets return sigmoid disparities at 4 scales
(full, 1/2, 1/4, 1/8 resolution), mapped to depth in ``[min_depth, max_depth]`` by :func:`disp_to_depth`.
:func:`param_counts` counts each net's parts (``kbr train fit`` prints them).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from train.checks import check_shape
from train.config import ConfigError, DepthConfig, ModelConfig, PoseConfig
from train.geometry import intrinsics_matrix, pose_vec_to_mat

N_SCALES = 4


def disp_to_depth(disp: torch.Tensor, min_depth: float = DepthConfig.min_depth,
                  max_depth: float = DepthConfig.max_depth) -> tuple[torch.Tensor, torch.Tensor]:
    """Sigmoid disparity in [0, 1] to (scaled disparity, depth in [min_depth, max_depth]); any shape."""
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    lo, hi = 1 / max_depth, 1 / min_depth
    scaled = lo + (hi - lo) * disp
    return scaled, 1 / scaled


def check_encoder(name: str, key: str = "encoder") -> None:
    """Fail unless ``name`` is a timm model (a pretrained tag such as ``.a1_in1k`` or an ``hf-hub:`` name passes).

    Args:
        name: the timm model name.
        key: the config key that named it (for the message).

    Raises:
        ConfigError: an unknown name, with the closest timm model names.
    """
    import difflib

    import timm

    if not isinstance(name, str) or name.startswith(("hf-hub:", "hf_hub:", "local-dir:")) or timm.is_model(name):
        return
    near = difflib.get_close_matches(str(name).split(".")[0], timm.list_models(), n=5, cutoff=0.6)
    raise ConfigError(f"{key}={name}: unknown timm model" + (f" (closest: {', '.join(near)})" if near else
                                                            " (see timm.list_models())"))


def check_encoders(cfg: ModelConfig) -> None:
    """:func:`check_encoder` on the depth and pose encoders of a ``model`` section (before building anything).

    Raises:
        ConfigError: an encoder that is not a timm model.
    """
    check_encoder(cfg.depth.encoder, "model.depth.encoder")
    check_encoder(cfg.pose.encoder, "model.pose.encoder")


def _timm_encoder(name: str, pretrained: bool, in_chans: int = 3, **kwargs) -> nn.Module:
    import timm

    check_encoder(name)
    try:
        return timm.create_model(name, pretrained=pretrained, features_only=True, in_chans=in_chans, **kwargs)
    except RuntimeError as e:  # timm: "features_only not implemented for ..."
        raise ConfigError(f"encoder {name!r} cannot be built with features_only=True: {e}") from None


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
        pretrained: timm's weights.
        img_size: size the timm model is built for (its tables or position embeddings); None: timm's default
            (the authors build BEiT at its native size and interpolate from there).
        hooks: the 4 blocks to read (zero-based); None: :func:`dpt_hooks`.
        readout: ``project`` or ``ignore``.
        **timm_kwargs: more arguments of ``timm.create_model`` (``depth``, ``embed_dim``: small test models).
    """

    def __init__(self, name: str, pretrained: bool = False, img_size: tuple[int, int] | None = None,
                 hooks: tuple[int, ...] | None = None, readout: str = "project", **timm_kwargs):
        super().__init__()
        import timm
        from timm.models.beit import Beit

        check_encoder(name)
        if readout not in ("project", "ignore"):
            raise ConfigError(f"readout must be 'project' or 'ignore', got {readout!r}")
        kw = {"num_classes": 0, **timm_kwargs}
        if img_size is not None:
            kw["img_size"] = tuple(img_size)
        try:
            model = timm.create_model(name, pretrained=pretrained, dynamic_img_size=True, **kw)
        except TypeError:  # BEiT (and non-ViT models) take no dynamic_img_size
            model = timm.create_model(name, pretrained=pretrained, **kw)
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


class DepthNet(nn.Module):
    """timm encoder + decoder: (B, 3, H, W) in [0, 1] -> list of (B, 1, H/2^s, W/2^s) sigmoid disparity.

    Args:
        encoder: timm model name.
        decoder: ``dispnet`` or ``dpt`` (ViT/BEiT encoders).
        pretrained: load timm's ImageNet weights (needs the hub or a local cache).
        img_size: ``dpt`` only: the size the ViT/BEiT is built for (None: timm's default, the native size of
            its weights). Inputs of any multiple of the patch size work whatever it is (see :class:`ViTEncoder`).
        min_depth: depth of disparity 1.
        max_depth: depth of disparity 0.
        hooks: ``dpt`` only: the 4 blocks read (None: :func:`dpt_hooks`, the authors' choice).
        readout: ``dpt`` only: ``project`` (the authors') or ``ignore``.
    """

    def __init__(self, encoder: str = "convnext_base", decoder: str = DepthConfig.decoder, pretrained: bool = False,
                 img_size: tuple[int, int] | None = DepthConfig.img_size, min_depth: float = DepthConfig.min_depth,
                 max_depth: float = DepthConfig.max_depth, hooks: tuple[int, ...] | None = None,
                 readout: str = "project"):
        super().__init__()
        self.min_depth, self.max_depth = min_depth, max_depth
        self.decoder_name = decoder
        if decoder == "dispnet":
            self.encoder = _timm_encoder(encoder, pretrained)
            info = self.encoder.feature_info
            self.decoder = DispNetDecoder(info.channels(), info.reduction())
        elif decoder == "dpt":
            self.encoder = ViTEncoder(encoder, pretrained, img_size=img_size, hooks=hooks, readout=readout)
            self.decoder = DPTDecoder(self.encoder.channels)
        else:
            raise ValueError(f"decoder must be 'dispnet' or 'dpt', got {decoder!r}")
        # ImageNet normalisation, applied inside so that callers pass images in [0, 1].
        cfg = getattr(self.encoder, "pretrained_cfg", None) or {}
        self.register_buffer("mean", torch.tensor(cfg.get("mean", (0.485, 0.456, 0.406))).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(cfg.get("std", (0.229, 0.224, 0.225))).view(1, 3, 1, 1), False)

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


def _pose_head(ch: int, cout: int, kind: str = PoseConfig.head) -> nn.Sequential:
    """One output head of the pose net on the squeezed ``ch``-channel map; the caller pools its output.

    ``conv``: the authors' pose/focal/offset decoders (src/networks/pose.py: _get_pose_dec, _get_focal_dec,
    _get_offset_dec): 2 x (3x3 conv + ReLU) at ``ch`` channels, then a 1x1 conv. ``linear``: global average
    pooling, then a 1x1 conv (a linear layer on the pooled feature, SfM-Learner / Monodepth2's light head).
    """
    if kind == "conv":
        return nn.Sequential(nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU(True), nn.Conv2d(ch, ch, 3, padding=1),
                             nn.ReLU(True), nn.Conv2d(ch, cout, 1))
    if kind == "linear":
        return nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(ch, cout, 1))
    raise ConfigError(f"model.pose.head must be 'conv' or 'linear', got {kind!r}")


class PoseNet(nn.Module):
    """Relative pose and (optionally) intrinsics from a channel-concatenated image pair.

    The decoders are the authors' (``src/networks/pose.py``, after SfM-Learner and DiW): the encoder's last map is
    squeezed to 256 channels (1x1 conv + ReLU); the pose head, and with ``learn_K`` a focal and a principal-point
    head, are each 2 x (3x3 conv 256 + ReLU), a 1x1 conv and global average pooling; the pose is scaled by
    ``pose_scale`` (their ``pose_eps = 0.01``), the focal lengths go through softplus and the principal point
    through sigmoid, then both are scaled by the image's W and H. The authors' pose conv has 12 outputs (a pose for
    each of 2 images, a legacy of SfM-Learner that their docstring keeps only for old checkpoints) of which their
    trainer uses the first 6; this one has those 6 (1,542 parameters fewer, the same function).

    ``head="linear"`` replaces each decoder by pooling + one linear layer. Trained from random weights at 64x96
    (the ``tiny`` config) the authors' three-layer heads move the pose so fast under AdamW that the depth net's
    sigmoid saturates within 20-60 steps (every pixel at min or max depth, where no gradient is left; issue 16,
    measured at lr 1e-3 and 2e-4); the linear head does not. ``kbr`` and ``kbr_pp`` keep the authors' heads.

    Args:
        encoder: timm model name (the first conv takes 6 channels).
        pretrained: timm weights (the 3-channel stem is tiled by timm).
        learn_K: add the focal-length (softplus) and principal-point (sigmoid) heads.
        pose_scale: multiplies the pose outputs so the initial motion is small.
        head: ``conv`` (the authors') or ``linear`` (see above).
    """

    def __init__(self, encoder: str = "convnext_tiny", pretrained: bool = False, learn_K: bool = PoseConfig.learn_K,
                 pose_scale: float = PoseConfig.pose_scale, head: str = PoseConfig.head):
        super().__init__()
        self.encoder = _timm_encoder(encoder, pretrained, in_chans=6)
        ch = self.encoder.feature_info.channels()[-1]
        self.squeeze = nn.Sequential(nn.Conv2d(ch, 256, 1), nn.ReLU(True))
        self.pose = _pose_head(256, 6, head)
        self.learn_K = learn_K
        if learn_K:
            self.focal = _pose_head(256, 2, head)
            self.centre = _pose_head(256, 2, head)
        self.pose_scale = pose_scale
        cfg = getattr(self.encoder, "pretrained_cfg", None) or {}
        mean = torch.tensor(cfg.get("mean", (0.485, 0.456, 0.406))).repeat(2).view(1, 6, 1, 1)
        std = torch.tensor(cfg.get("std", (0.229, 0.224, 0.225))).repeat(2).view(1, 6, 1, 1)
        self.register_buffer("mean", mean, False)
        self.register_buffer("std", std, False)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Pose mapping points of view ``a`` into view ``b``.

        Args:
            a: (B, 3, H, W) image in [0, 1].
            b: (B, 3, H, W) image in [0, 1].

        Returns:
            (T_ab (B, 4, 4), K (B, 3, 3) in pixels of the current (H, W), or None without learned K).
        """
        check_shape(a, "B 3 H W", "a")
        if a.shape != b.shape:
            raise ValueError(f"a {tuple(a.shape)} and b {tuple(b.shape)} differ")
        H, W = a.shape[-2:]
        x = (torch.cat([a, b], 1) - self.mean) / self.std
        f = self.squeeze(self.encoder(x)[-1])
        v = self.pose_scale * self.pose(f).float().mean((2, 3))
        T = pose_vec_to_mat(v[:, :3], v[:, 3:])
        if not self.learn_K:
            return T, None
        focal = F.softplus(self.focal(f).float().mean((2, 3)))
        centre = torch.sigmoid(self.centre(f).float().mean((2, 3)))
        # Normalised -> pixels of the current size as the authors' resize_K (src/tools/geometry.py: fx = f*W,
        # cx = c*W); -0.5 because pixel centres are integers here (train/geometry.py), so c in [0, 1] spans
        # the image [-0.5, W - 0.5].
        K = intrinsics_matrix(focal[:, 0] * W, focal[:, 1] * H, centre[:, 0] * W - 0.5, centre[:, 1] * H - 0.5)
        return T, K


def create_depth_net(encoder: str, decoder: str = DepthConfig.decoder, pretrained: bool = False,
                     **kwargs) -> DepthNet:
    """Factory for :class:`DepthNet` (timm-style); the configs' defaults live in ``train/configs/kbr.yaml`` only."""
    return DepthNet(encoder, decoder, pretrained, **kwargs)


def create_pose_net(encoder: str, pretrained: bool = False, **kwargs) -> PoseNet:
    """Factory for :class:`PoseNet`."""
    return PoseNet(encoder, pretrained, **kwargs)


def build_depth_net(cfg: DepthConfig | dict, *, pretrained: bool | None = None) -> DepthNet:
    """The depth net a config's ``model.depth`` section describes.

    Args:
        cfg: the section, as a :class:`~train.config.DepthConfig` or the resolved-config dict.
        pretrained: overrides ``cfg.pretrained`` (checkpoint loading passes False).

    Returns:
        The depth net (randomly initialised, or with timm's weights when pretrained).
    """
    if not isinstance(cfg, DepthConfig):
        cfg = DepthConfig.from_dict(cfg)
    return create_depth_net(cfg.encoder, cfg.decoder, bool(cfg.pretrained if pretrained is None else pretrained),
                            img_size=cfg.img_size, min_depth=cfg.min_depth, max_depth=cfg.max_depth)


def build_pose_net(cfg: PoseConfig | dict) -> PoseNet:
    """The pose net a config's ``model.pose`` section describes.

    Args:
        cfg: the section, as a :class:`~train.config.PoseConfig` or the resolved-config dict.

    Returns:
        The pose net.
    """
    if not isinstance(cfg, PoseConfig):
        cfg = PoseConfig.from_dict(cfg)
    return create_pose_net(cfg.encoder, bool(cfg.pretrained), learn_K=cfg.learn_K, pose_scale=cfg.pose_scale,
                           head=cfg.head)


def count_params(module: nn.Module) -> int:
    """Number of parameters of ``module`` (shared tensors once)."""
    return sum(p.numel() for p in module.parameters())


def param_counts(depth: DepthNet, pose: PoseNet) -> dict[str, int]:
    """Parameters of each net and of its parts.

    Args:
        depth: the depth net.
        pose: the pose net.

    Returns:
        ``depth``, ``depth.encoder``, ``depth.decoder``, ``pose``, ``pose.encoder``, ``pose.squeeze``,
        ``pose.pose`` and, with learned intrinsics, ``pose.intrinsics`` (the focal and principal-point heads).
    """
    out = {"depth": count_params(depth), "depth.encoder": count_params(depth.encoder),
           "depth.decoder": count_params(depth.decoder), "pose": count_params(pose),
           "pose.encoder": count_params(pose.encoder), "pose.squeeze": count_params(pose.squeeze),
           "pose.pose": count_params(pose.pose)}
    if pose.learn_K:
        out["pose.intrinsics"] = count_params(pose.focal) + count_params(pose.centre)
    return out


def format_param_counts(counts: dict[str, int]) -> str:
    """One line from :func:`param_counts`, e.g. ``params: depth 1,234 (encoder ..., decoder ...); pose ...``."""
    pose = [f"encoder {counts['pose.encoder']:,}", f"squeeze {counts['pose.squeeze']:,}",
            f"pose head {counts['pose.pose']:,}"]
    if "pose.intrinsics" in counts:
        pose.append(f"intrinsics heads {counts['pose.intrinsics']:,}")
    return (f"params: depth {counts['depth']:,} (encoder {counts['depth.encoder']:,}, decoder "
            f"{counts['depth.decoder']:,}); pose {counts['pose']:,} ({', '.join(pose)})")
