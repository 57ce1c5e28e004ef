"""Safe checkpoint loading, and the KBR authors' PyTorch Lightning checkpoint mapped onto our depth net.

Every checkpoint is unpickled with ``torch.load(weights_only=True)``: tensors and plain Python types only, so a
file cannot run code when it is opened. Our own ``last.pt``/``best.pt`` need three numpy names besides (the
NumPy RNG state is an array; ``SAFE_GLOBALS``); the authors' Lightning file may name Lightning's
``AttributeDict``, which is read as an ``OrderedDict`` (``LIGHTNING_GLOBALS``). A file that needs any other global is
refused with a one-line error naming it (:func:`load_checkpoint`).

The authors' checkpoint (``kbr.ckpt``, jspenmar/slowtv_monodepth) holds ``state_dict`` with the depth net under
``nets.depth.`` and its ``DepthNet`` arguments in ``hyper_parameters['cfg']['net']['depth']`` (``enc_name``,
``pretrained``, ``dec_name``, ``out_scales``, ...); their ``api/quickstart/run.py`` ``load_model`` reads the same
two entries. Their monodepth decoder (``api/quickstart/networks/decoders/monodepth.py``) keeps its convolutions
in one ``ModuleList`` named ``decoder``: for levels i = 4..0 ``upconv_i_0`` then ``upconv_i_1`` (a reflect-padded
3x3 conv + ELU, ``.conv.``), then one ``outconv_s`` per output scale s in ``out_scales`` order (a reflect-padded
3x3 conv, sigmoid). Ours (``train.models.DispNetDecoder``) is the same network with named parts: level i is
``up[4 - i]``/``fuse[4 - i]`` and ``outconv_s`` is ``heads[2**s]``; the encoder is the same timm
``features_only`` model under ``encoder.``. :func:`lightning_to_ours` and :func:`ours_to_lightning` map the keys
both ways. The authors standardise images with the ImageNet mean and std, which the loaded net applies.

``train`` imports nothing of ``eval``; ``eval.predict`` registers :func:`is_lightning_checkpoint` and
``train.export.load_lightning_depth_net`` as its ``lightning`` loader.
"""

from __future__ import annotations

import collections
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kbr.train.config import DepthConfig, parse_config
from kbr.train.models.encoders import IMAGENET_MEAN, IMAGENET_STD
from kbr.train.models.weight_files import load_torch

DEPTH_PREFIX = "nets.depth."
N_LEVELS = 5  # the authors' monodepth decoder: levels i = 4..0


def _numpy_globals() -> list:
    """The NumPy names an array pickles with (``numpy.core`` became ``numpy._core`` in NumPy 2: both spellings)."""
    core = getattr(np, "_core", None) or np.core
    return [(core.multiarray._reconstruct, "numpy.core.multiarray._reconstruct"),
            (core.multiarray._reconstruct, "numpy._core.multiarray._reconstruct"), np.ndarray, np.dtype,
            type(np.dtype(np.uint32))]


SAFE_GLOBALS = _numpy_globals() + [collections.OrderedDict, collections.defaultdict]
# Lightning's AttributeDict (a dict subclass) is read as an OrderedDict: torch's weights-only unpickler fills
# only plain dict types, and Lightning need not be installed.
LIGHTNING_GLOBALS = [(collections.OrderedDict, name) for name in (
    "pytorch_lightning.utilities.parsing.AttributeDict",
    "lightning.pytorch.utilities.parsing.AttributeDict",
    "lightning_fabric.utilities.data.AttributeDict",
    "lightning.fabric.utilities.data.AttributeDict",
)]


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with the globals our and the authors' checkpoints need.

    Args:
        path: the checkpoint.
        map_location: where tensors go.

    Returns:
        The unpickled object.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a torch checkpoint (empty, text, random bytes: the error says which) or a
            damaged one, or it needs a global that is not allow-listed (``UnsafeFile``: the error names them; such a
            file could run code when unpickled, so it is never loaded).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    return load_torch(path, SAFE_GLOBALS + LIGHTNING_GLOBALS, map_location=map_location)


def _pickle_record(path: str | Path) -> bytes | None:
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            if any("/code/" in n for n in names):  # TorchScript
                return None
            pkl = [n for n in names if n.endswith("/data.pkl")]
            return z.read(pkl[0]) if pkl else None
    except (zipfile.BadZipFile, OSError, KeyError):
        return None


def is_lightning_checkpoint(path: str | Path) -> bool:
    """True for a torch zip whose pickle record holds ``state_dict``, ``hyper_parameters`` and ``nets.depth.``.

    Cheap: it reads the small pickle record, not the tensors.
    """
    rec = _pickle_record(path)
    return rec is not None and all(m in rec for m in (b"state_dict", b"hyper_parameters", DEPTH_PREFIX.encode()))


def lightning_depth_config(ck: dict, path: str | Path = "checkpoint") -> dict:
    """The authors' ``DepthNet`` arguments, ``hyper_parameters['cfg']['net']['depth']``, checked.

    Raises:
        ValueError: the entry is missing, or the net is not one we can rebuild (a timm encoder with the
            ``monodepth`` decoder, no mask or virtual-stereo outputs).
    """
    try:
        cfg = dict(ck["hyper_parameters"]["cfg"]["net"]["depth"])
    except (KeyError, TypeError):
        raise ValueError(f"{path}: no hyper_parameters['cfg']['net']['depth'] (the DepthNet arguments)") from None
    if "enc_name" not in cfg:
        raise ValueError(f"{path}: hyper_parameters['cfg']['net']['depth'] has no enc_name")
    if cfg.get("dec_name", "monodepth") != "monodepth":
        raise ValueError(f"{path}: decoder {cfg['dec_name']!r}: only the authors' 'monodepth' decoder maps onto ours")
    if str(cfg["enc_name"]).startswith("dpt_"):
        raise ValueError(f"{path}: encoder {cfg['enc_name']!r}: the authors' DPT encoders do not map onto ours")
    if cfg.get("use_virtual_stereo") or cfg.get("mask_name"):
        raise ValueError(f"{path}: virtual-stereo or mask outputs are not supported (use_virtual_stereo, mask_name)")
    return cfg


def _out_scales(cfg: dict) -> list[int]:
    s = cfg.get("out_scales", (0, 1, 2, 3))
    return [int(s)] if isinstance(s, int) else [int(x) for x in s]


def lightning_to_ours(state: dict[str, torch.Tensor], out_scales: list[int]) -> dict[str, torch.Tensor]:
    """Map the authors' ``nets.depth.*`` keys onto our ``DepthNet`` keys (other nets are dropped).

    Args:
        state: the Lightning ``state_dict``.
        out_scales: the net's ``out_scales``, in order (they name the output convolutions).

    Returns:
        Our depth net's state dict (``encoder.*``, ``decoder.up|fuse|heads.*``).

    Raises:
        ValueError: a depth key that is neither encoder nor a known decoder convolution.
    """
    out = {}
    dec = "decoders.disp.decoder."
    for key, value in state.items():
        if not key.startswith(DEPTH_PREFIX):
            continue
        k = key[len(DEPTH_PREFIX):]
        if k.startswith("encoder."):
            out[k] = value
            continue
        if not k.startswith(dec):
            raise ValueError(f"unexpected depth-net key {key!r}")
        idx, _, rest = k[len(dec):].partition(".")
        idx = int(idx)
        if idx < 2 * N_LEVELS:
            level, part = N_LEVELS - 1 - idx // 2, ("up", "fuse")[idx % 2]
            out[f"decoder.{part}.{N_LEVELS - 1 - level}.{rest}"] = value
        elif idx - 2 * N_LEVELS < len(out_scales):
            out[f"decoder.heads.{2 ** out_scales[idx - 2 * N_LEVELS]}.conv.{rest}"] = value
        else:
            raise ValueError(f"depth-net key {key!r}: no output scale for convolution {idx} (out_scales {out_scales})")
    return out


def ours_to_lightning(state: dict[str, torch.Tensor], out_scales: list[int] = (0, 1, 2, 3)) -> dict[str, torch.Tensor]:
    """Our ``DepthNet`` state dict in the authors' layout (``nets.depth.*``): the inverse of ``lightning_to_ours``."""
    out = {}
    for k, value in state.items():
        if k.startswith("encoder."):
            out[DEPTH_PREFIX + k] = value
            continue
        _, part, idx, rest = k.split(".", 3)
        if part in ("up", "fuse"):
            out[f"{DEPTH_PREFIX}decoders.disp.decoder.{2 * int(idx) + (part == 'fuse')}.{rest}"] = value
        elif part == "heads":
            scale = int(idx).bit_length() - 1
            if scale in out_scales:
                conv = 2 * N_LEVELS + list(out_scales).index(scale)
                out[f"{DEPTH_PREFIX}decoders.disp.decoder.{conv}.{rest.removeprefix('conv.')}"] = value
    return out


def build_lightning_depth_net(ck: dict, path: str | Path = "checkpoint"):
    """Our ``DepthNet`` with the weights of an authors' Lightning checkpoint (built with ``pretrained=False``).

    Args:
        ck: the loaded checkpoint (``load_checkpoint``).
        path: what to call it in errors.

    Returns:
        (net, config): the depth net with ImageNet standardisation, and our ``model.depth`` section for it.

    Raises:
        ValueError: an unsupported net, or weights that do not fit the rebuilt net (the error names the keys).
    """
    from kbr.train.models.factory import build_depth_net

    if not isinstance(ck, dict) or "state_dict" not in ck:
        raise ValueError(f"{path}: not a Lightning checkpoint (no state_dict)")
    cfg = lightning_depth_config(ck, path)
    ours = DepthConfig(encoder=str(cfg["enc_name"]), decoder="dispnet", pretrained=False)
    net = build_depth_net(ours, pretrained=False)
    if len(net.decoder.strides) != N_LEVELS:
        raise ValueError(f"{path}: encoder {cfg['enc_name']!r} has strides {net.decoder.reductions}; the authors' "
                         f"decoder has {N_LEVELS} levels (an encoder of stride 32)")
    state = lightning_to_ours(ck["state_dict"], _out_scales(cfg))
    load_depth_state(net, state, path, allow_missing_heads=True)
    net.mean.copy_(torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
    net.std.copy_(torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
    return net, ours


def load_depth_state(net: torch.nn.Module, state: dict, path: str | Path, allow_missing_heads: bool = False) -> None:
    """Load a depth-net state dict, with a one-line error naming the keys that do not fit.

    Args:
        net: our depth net.
        state: its state dict from a checkpoint.
        path: what to call the checkpoint in errors.
        allow_missing_heads: accept missing coarse output heads (a net trained with fewer ``out_scales``); the
            full-resolution head is always required.

    Raises:
        ValueError: missing or unexpected keys, or tensors of another shape.
    """
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    if allow_missing_heads:
        missing = [k for k in missing if not (k.startswith("decoder.heads.") and not k.startswith("decoder.heads.1."))]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = [f"{label} {', '.join(v[:3])}{' ...' if len(v) > 3 else ''}" for label, v in
                 (("missing", missing), ("unexpected", unexpected), ("shape", shapes)) if v]
        raise ValueError(f"{path}: depth-net weights do not fit the net ({'; '.join(parts)})")
    net.load_state_dict(state, strict=False)


def depth_state_for_init(path: str | Path, ck: Any = None) -> tuple[dict[str, torch.Tensor], dict, str]:
    """The depth-net weights of a checkpoint to start training from, with the net they were trained as.

    Args:
        path: our ``last.pt``/``best.pt`` or the authors' Lightning ``.ckpt``.
        ck: the checkpoint already loaded from ``path`` (``load_checkpoint``), or None to load it.

    Returns:
        (state dict in our keys, the ``model.depth`` fields that must match: encoder and decoder, the kind:
        ``kbr`` or ``lightning``).

    Raises:
        ValueError: neither kind, or unreadable.
    """
    ck = load_checkpoint(path) if ck is None else ck
    if isinstance(ck, dict) and "kbr_format" in ck:
        depth = parse_config(ck["config"], f"{path}: its config").model.depth
        return ck["model"]["depth"], {"encoder": depth.encoder, "decoder": depth.decoder}, "kbr"
    if isinstance(ck, dict) and "state_dict" in ck and "hyper_parameters" in ck:
        cfg = lightning_depth_config(ck, path)
        state = lightning_to_ours(ck["state_dict"], _out_scales(cfg))
        return state, {"encoder": str(cfg["enc_name"]), "decoder": "dispnet"}, "lightning"
    raise ValueError(f"{path}: neither a kbr train checkpoint nor the authors' Lightning checkpoint")


def init_depth_weights(net: torch.nn.Module, path: str | Path, depth_cfg: DepthConfig) -> str:
    """Start a depth net from a checkpoint's depth-net weights (``kbr train fit --init``).

    Only the depth net's weights are taken: the pose net, the optimizer, the schedule and the step counters
    start fresh.

    Args:
        net: the run's depth net, built from ``depth_cfg``.
        path: our ``last.pt``/``best.pt`` or the authors' Lightning ``.ckpt``.
        depth_cfg: the run's ``model.depth`` section; its encoder and decoder must be the checkpoint's.

    Returns:
        The kind of checkpoint read: ``kbr`` or ``lightning``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unreadable or unsafe file, another architecture, or weights that do not fit.
    """
    state, arch, kind = depth_state_for_init(path)
    want = {"encoder": depth_cfg.encoder, "decoder": depth_cfg.decoder}
    if want != arch:
        raise ValueError(f"--init {path}: its depth net is {arch['encoder']} + {arch['decoder']}, the config's "
                         f"model.depth is {want['encoder']} + {want['decoder']} (set model.depth.encoder/decoder)")
    load_depth_state(net, state, path, allow_missing_heads=kind == "lightning")
    return kind
