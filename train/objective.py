"""The self-supervised objective: `compute_loss` on one batch, and `KBRModel`, the depth + pose nets under one
module whose forward pass is that loss (what the training loop optimises and DDP wraps)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import nullcontext

import torch
import torch.nn as nn
import torch.nn.functional as F

from train.geometry import invert_pose, warp
from train.losses import min_reprojection, photometric_error, resize_like, smoothness
from train.models import create_depth_net, create_pose_net, disp_to_depth


def compute_loss(depth_net: nn.Module, pose_net: nn.Module, imgs: torch.Tensor, aug: torch.Tensor,
                 K: torch.Tensor | None, *, learn_K: bool = True, fwd_pose: bool = False, ssim_alpha: float = 0.85,
                 smooth_weight: float = 1e-3, automask: bool = True, min_reproj: bool = True,
                 min_depth: float = 0.1, max_depth: float = 100.0,
                 autocast: Callable = nullcontext) -> tuple[torch.Tensor, dict]:
    """The self-supervised objective on one batch.

    Args:
        depth_net: (B, 3, H, W) -> list of (B, 1, H/2^s, W/2^s) sigmoid disparity.
        pose_net: (a, b) -> (T_ab (B, 4, 4), K (B, 3, 3) or None).
        imgs: (B, 1 + S, 3, H, W) un-augmented views ``[target, supports...]`` (loss images).
        aug: (B, 1 + S, 3, H, W) augmented views (network inputs).
        K: (B, 3, 3) intrinsics from the index (used when ``learn_K`` is False).
        learn_K: use the pose net's intrinsics (averaged over the supports).
        fwd_pose: forward-motion constraint: supports before the target (view 1 of ``[t, t-k, t+k]``) go first
            into the pose net and the pose is inverted.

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
        K = torch.stack(Ks).float().mean(0)
    elif K is None:
        raise ValueError("learn_K is off: pass K")
    K = K.float()
    identity = None
    if automask:
        identity = torch.cat([photometric_error(imgs[:, j], target, ssim_alpha) for j in range(1, N)], 1)
    total, photo_sum, smooth_sum, mask_frac = 0.0, 0.0, 0.0, 0.0
    for s, disp in enumerate(disps):
        disp = disp.float()
        _, depth = disp_to_depth(resize_like(disp, target), min_depth, max_depth)
        reproj = torch.cat([photometric_error(warp(imgs[:, j], depth, poses[j - 1], K)[0], target, ssim_alpha)
                            for j in range(1, N)], 1)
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
        total = total + photo + smooth
        photo_sum += float(photo.detach())
        smooth_sum += float(smooth.detach())
        mask_frac += float(mask.float().mean())
    n = len(disps)
    stats = {"photo": photo_sum / n, "smooth": smooth_sum / n, "automask": mask_frac / n,
             "fx": float(K[:, 0, 0].detach().mean() / W), "fy": float(K[:, 1, 1].detach().mean() / H)}
    return total / n, stats


class KBRModel(nn.Module):
    """Depth + pose nets under one module (one DDP wrapper); ``forward(batch)`` returns (loss, stats)."""

    def __init__(self, cfg: dict):
        super().__init__()
        m = cfg["model"]
        d, p = dict(m["depth"]), dict(m["pose"])
        self.cfg = cfg
        self.depth = create_depth_net(d["encoder"], d.get("decoder", "dispnet"), bool(d.get("pretrained", False)),
                                      img_size=d.get("img_size"), min_depth=d.get("min_depth", 0.1),
                                      max_depth=d.get("max_depth", 100.0))
        self.pose = create_pose_net(p["encoder"], bool(p.get("pretrained", False)), learn_K=p.get("learn_K", True),
                                    pose_scale=p.get("pose_scale", 0.01))
        self.autocast: Callable = nullcontext

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        m, lc = self.cfg["model"], self.cfg.get("loss", {})
        return compute_loss(self.depth, self.pose, batch["imgs"], batch["aug"], batch.get("K"),
                            learn_K=m["pose"].get("learn_K", True), fwd_pose=m["pose"].get("fwd_pose", False),
                            ssim_alpha=lc.get("ssim_alpha", 0.85), smooth_weight=lc.get("smooth_weight", 1e-3),
                            automask=lc.get("automask", True), min_reproj=lc.get("min_reproj", True),
                            min_depth=m["depth"].get("min_depth", 0.1), max_depth=m["depth"].get("max_depth", 100.0),
                            autocast=self.autocast)
