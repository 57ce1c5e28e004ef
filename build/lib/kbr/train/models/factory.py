"""Building the nets, from arguments or from a config section, and counting their parameters.

``create_*`` take arguments (timm-style); ``build_*`` take a config section, the one way the objective and
checkpoint loading make the nets; ``kbr train fit`` prints :func:`param_counts`.
"""

from __future__ import annotations

import torch.nn as nn

from kbr.train.config import DepthConfig, PoseConfig
from kbr.train.models.depth import DepthNet
from kbr.train.models.pose import PoseNet
from kbr.train.sections import default_of


def create_depth_net(encoder: str, decoder: str = default_of(DepthConfig, "decoder"), pretrained: bool | str = False,
                     **kwargs) -> DepthNet:
    """Factory for :class:`DepthNet` (timm-style); the configs' defaults live in ``train/configs/kbr.yaml`` only."""
    return DepthNet(encoder, decoder, pretrained, **kwargs)


def create_pose_net(encoder: str, pretrained: bool | str = False, **kwargs) -> PoseNet:
    """Factory for :class:`PoseNet`."""
    return PoseNet(encoder, pretrained, **kwargs)


def build_depth_net(cfg: DepthConfig, *, pretrained: bool | str | None = None) -> DepthNet:
    """The depth net a config's ``model.depth`` section describes.

    Args:
        cfg: the section.
        pretrained: overrides ``cfg.pretrained`` (checkpoint loading passes False).

    Returns:
        The depth net (randomly initialised, or from its weights: ``train.models.weights``).
    """
    return create_depth_net(cfg.encoder, cfg.decoder, cfg.pretrained if pretrained is None else pretrained,
                            img_size=cfg.img_size, min_depth=cfg.min_depth, max_depth=cfg.max_depth)


def build_pose_net(cfg: PoseConfig, *, pretrained: bool | str | None = None) -> PoseNet:
    """The pose net a config's ``model.pose`` section describes.

    Args:
        cfg: the section.
        pretrained: overrides ``cfg.pretrained`` (checkpoint loading passes False).

    Returns:
        The pose net.
    """
    return create_pose_net(cfg.encoder, cfg.pretrained if pretrained is None else pretrained,
                           learn_K=cfg.learn_K, pose_scale=cfg.pose_scale, head=cfg.head)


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
