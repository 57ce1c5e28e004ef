"""The self-supervised objective: `compute_loss` on one batch, and `KBRModel`.

`KBRModel` holds the depth + pose nets under one module whose forward pass is that loss (what the training
loop optimises and DDP wraps).
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import nullcontext

import torch
import torch.nn as nn
import torch.nn.functional as F

from kbr.train.config import DepthConfig, LossConfig, ModelConfig, PoseConfig
from kbr.train.geometry import invert_pose, warp
from kbr.train.losses import min_reprojection, photometric_error, resize_like, smoothness
from kbr.train.models.depth import disp_to_depth
from kbr.train.models.factory import build_depth_net, build_pose_net
from kbr.train.sections import default_of


def compute_loss(depth_net: nn.Module, pose_net: nn.Module, imgs: torch.Tensor, aug: torch.Tensor,
                 K: torch.Tensor | None, *,
                 learn_K: bool = default_of(PoseConfig, "learn_K"),
                 fwd_pose: bool = default_of(PoseConfig, "fwd_pose"),
                 ssim_alpha: float = default_of(LossConfig, "ssim_alpha"),
                 smooth_weight: float = default_of(LossConfig, "smooth_weight"),
                 automask: bool = default_of(LossConfig, "automask"),
                 min_reproj: bool = default_of(LossConfig, "min_reproj"),
                 min_depth: float = default_of(DepthConfig, "min_depth"),
                 max_depth: float = default_of(DepthConfig, "max_depth"),
                 autocast: Callable = nullcontext, k_pair: str = "first",
                 capture: dict | None = None) -> tuple[torch.Tensor, dict]:
    """The self-supervised objective on one batch.

    Args:
        depth_net: (B, 3, H, W) -> list of (B, 1, H/2^s, W/2^s) sigmoid disparity.
        pose_net: (a, b) -> (T_ab (B, 4, 4), K (B, 3, 3) or None).
        imgs: (B, 1 + S, 3, H, W) un-augmented views ``[target, supports...]`` (loss images).
        aug: (B, 1 + S, 3, H, W) augmented views (network inputs).
        K: (B, 3, 3) intrinsics from the index (used when ``learn_K`` is False).
        learn_K: use the pose net's intrinsics (see ``k_pair``) instead of ``K``.
        fwd_pose: forward-motion constraint: supports before the target (view 1 of ``[t, t-k, t+k]``) go first
            into the pose net and the pose is inverted.
        ssim_alpha: SSIM weight of the photometric error.
        smooth_weight: smoothness weight at full resolution (halved per scale).
        automask: Monodepth2's static-pixel automask.
        min_reproj: per-pixel minimum over supports (else their mean).
        min_depth: depth of disparity 1.
        max_depth: depth of disparity 0.
        autocast: context manager the networks run under (mixed precision).
        k_pair: with ``learn_K``, which pose-net pass gives K: ``first`` (the pair of the first support, as the
            authors' ``src/core/trainer.py: forward``, "use only the Ks predicted for the first support image")
            or ``mean`` (the mean over the supports).
        capture: when a dict, it receives the first sample's full-scale views for the TensorBoard panel
            (detached, on the CPU): ``target`` (3, H, W), ``disp`` (1, H, W), ``warped`` (the first support
            warped to the target, 3, H, W) and ``automask`` (1, H, W, True where a warp won).

    Returns:
        (scalar loss, stats dict of floats).
    """
    if imgs.ndim != 5 or imgs.shape != aug.shape:
        raise ValueError(f"imgs/aug must be (B, 1+S, 3, H, W) and alike, got {tuple(imgs.shape)}, {tuple(aug.shape)}")
    B, N, _, H, W = imgs.shape
    target = imgs[:, 0]
    with autocast():
        disps = depth_net(aug[:, 0])
    poses, Ks = [], []
    for j in range(1, N):
        with autocast():
            if fwd_pose and j == 1:
                T, Kp = pose_net(aug[:, j], aug[:, 0])
                T = invert_pose(T.float())
            else:
                T, Kp = pose_net(aug[:, 0], aug[:, j])
        poses.append(T.float())
        Ks.append(Kp)
    if learn_K:
        if k_pair not in ("first", "mean"):
            raise ValueError(f"k_pair must be 'first' or 'mean', got {k_pair!r}")
        K = Ks[0].float() if k_pair == "first" else torch.stack(Ks).float().mean(0)
    elif K is None:
        raise ValueError("learn_K is off: pass K")
    K = K.float()
    identity = None
    if automask:
        identity = torch.cat([photometric_error(imgs[:, j], target, ssim_alpha) for j in range(1, N)], 1)
    total, parts = 0.0, []  # parts: per scale (photo, smooth, mask share), read back once below
    for s, disp in enumerate(disps):
        disp = disp.float()
        _, depth = disp_to_depth(resize_like(disp, target), min_depth, max_depth)
        warped = [warp(imgs[:, j], depth, poses[j - 1], K)[0] for j in range(1, N)]
        reproj = torch.cat([photometric_error(w, target, ssim_alpha) for w in warped], 1)
        if min_reproj:
            err, mask = min_reprojection(reproj, identity)
        else:  # average over supports (the automask still compares against the mean)
            err = reproj.mean(1, keepdim=True)
            mask = torch.ones_like(err, dtype=torch.bool)
            if identity is not None:
                mask = err < identity.mean(1, keepdim=True)
                err = torch.where(mask, err, identity.mean(1, keepdim=True))
        photo = err.mean()
        small = target if disp.shape[-2:] == target.shape[-2:] else F.interpolate(
            target, size=disp.shape[-2:], mode="bilinear", align_corners=False)
        smooth = smoothness(disp, small) * smooth_weight / 2**s
        if capture is not None and s == 0:
            capture.update(target=target[0].detach().cpu(), disp=resize_like(disp, target)[0].detach().cpu(),
                           warped=warped[0][0].detach().float().cpu(), automask=mask[0].detach().cpu())
        total = total + photo + smooth
        parts.append(torch.stack([photo.detach(), smooth.detach(), mask.float().mean()]))
    n = len(disps)
    sig0 = disps[0].detach().float()
    Kd = K.detach().mean(0)
    # One device-to-host copy for every logged number (each float() of a CUDA tensor is a sync of its own).
    values = torch.cat([torch.stack(parts).mean(0), torch.stack([sig0.mean(), sig0.std()]),
                        torch.stack([Kd[0, 0] / W, Kd[1, 1] / H, Kd[0, 2] / W, Kd[1, 2] / H])]).tolist()
    stats = dict(zip(("photo", "smooth", "automask", "sigmoid", "sigmoid_std", "fx", "fy", "cx", "cy"), values))
    return total / n, stats


class KBRModel(nn.Module):
    """Depth + pose nets under one module (one DDP wrapper); ``forward(batch)`` returns (loss, stats).

    :meth:`nets` is the hook a subclass overrides to train with part of the truth in place of a net (the learning
    check's oracles, tests/train/test_learning.py); ``fit`` takes such a subclass as ``model_cls``.

    Args:
        model: the ``model`` section (the nets).
        loss: the ``loss`` section (the objective).
    """

    def __init__(self, model: ModelConfig, loss: LossConfig):
        super().__init__()
        self.model_cfg = model
        self.loss_cfg = loss
        self.depth = build_depth_net(model.depth)
        self.pose = build_pose_net(model.pose)
        self.autocast: Callable = nullcontext
        self.capture: dict | None = None  # set to {} before a forward pass to receive its panel views

    def nets(self, batch: dict) -> tuple[Callable, Callable, torch.Tensor | None, bool]:
        """What the objective runs on ``batch``: (depth net, pose net, index K, learn K); here the two nets."""
        return self.depth, self.pose, batch.get("K"), self.model_cfg.pose.learn_K

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """The objective on a batch of ``imgs``, ``aug`` and (optional) ``K``: (scalar loss, stats).

        With ``self.capture`` a dict, the pass also fills it (``compute_loss``'s ``capture``).
        """
        m, lc = self.model_cfg, self.loss_cfg
        depth, pose, K, learn_K = self.nets(batch)
        return compute_loss(depth, pose, batch["imgs"], batch["aug"], K, learn_K=learn_K, fwd_pose=m.pose.fwd_pose,
                            ssim_alpha=lc.ssim_alpha, smooth_weight=lc.smooth_weight, automask=lc.automask,
                            min_reproj=lc.min_reproj, min_depth=m.depth.min_depth, max_depth=m.depth.max_depth,
                            autocast=self.autocast, capture=self.capture)
