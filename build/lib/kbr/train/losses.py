"""Self-supervised losses: SSIM, photometric error, minimum reprojection with automasking, smoothness."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.filters import filter2d, get_gaussian_kernel2d

from kbr.train.checks import check_shape


def ssim(x: torch.Tensor, y: torch.Tensor, window: int = 3, kernel: str = "box", c1: float = 0.01**2,
         c2: float = 0.03**2) -> torch.Tensor:
    """Per-pixel structural similarity with reflection padding.

    Args:
        x: (B, C, H, W) image in [0, 1].
        y: (B, C, H, W) image in [0, 1], the same shape.
        window: odd window size (3 as in Monodepth2/KBR).
        kernel: ``box`` (uniform window, the SS-MDE convention) or ``gaussian`` (sigma 1.5, kornia's metric).
        c1: stabiliser of the luminance term (for a dynamic range of 1).
        c2: stabiliser of the contrast-structure term (for a dynamic range of 1).

    Returns:
        (B, C, H, W) SSIM map in [-1, 1].
    """
    check_shape(x, "B C H W", "x")
    if x.shape != y.shape:
        raise ValueError(f"x {tuple(x.shape)} and y {tuple(y.shape)} differ")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be odd and positive, got {window}")
    if kernel == "box":
        k = torch.full((1, window, window), 1.0 / window**2, dtype=x.dtype, device=x.device)
    elif kernel == "gaussian":
        k = get_gaussian_kernel2d((window, window), (1.5, 1.5), device=x.device, dtype=x.dtype)
    else:
        raise ValueError(f"kernel must be 'box' or 'gaussian', got {kernel!r}")
    mx, my = filter2d(x, k, "reflect"), filter2d(y, k, "reflect")
    sxx = filter2d(x * x, k, "reflect") - mx * mx
    syy = filter2d(y * y, k, "reflect") - my * my
    sxy = filter2d(x * y, k, "reflect") - mx * my
    num = (2 * mx * my + c1) * (2 * sxy + c2)
    den = (mx * mx + my * my + c1) * (sxx + syy + c2)
    return num / den


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """``alpha * (1 - SSIM) / 2 + (1 - alpha) * L1``, averaged over channels.

    Args:
        pred: (B, C, H, W) synthesised image.
        target: (B, C, H, W) target image.
        alpha: weight of the SSIM term.

    Returns:
        (B, 1, H, W).
    """
    check_shape(pred, "B C H W", "pred")
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    l1 = (pred - target).abs().mean(1, keepdim=True)
    s = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * s + (1 - alpha) * l1


def min_reprojection(reproj: torch.Tensor, identity: torch.Tensor | None = None,
                     noise: float = 1e-5) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over supports, with Monodepth2's static-pixel automask.

    A pixel whose un-warped support already matches the target better than every warp (a static camera,
    an object moving with it) picks an identity error and so contributes no depth gradient.

    Args:
        reproj: (B, S, H, W) photometric errors of the S warped supports.
        identity: (B, S, H, W) errors of the un-warped supports, or None to disable automasking.
        noise: tiny random offset on the identity errors that breaks ties in favour of neither side.

    Returns:
        (loss map (B, 1, H, W), automask (B, 1, H, W) bool: True where a warped support won).
    """
    check_shape(reproj, "B S H W", "reproj")
    if identity is None:
        return reproj.min(1, keepdim=True)[0], torch.ones_like(reproj[:, :1], dtype=torch.bool)
    if identity.shape != reproj.shape:
        raise ValueError(f"identity {tuple(identity.shape)} and reproj {tuple(reproj.shape)} differ")
    identity = identity + noise * torch.randn_like(identity) if noise > 0 else identity
    both = torch.cat([identity, reproj], dim=1)
    value, idx = both.min(1, keepdim=True)
    return value, idx >= identity.shape[1]


def smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity (scalar).

    Args:
        disp: (B, 1, H, W) disparity.
        image: (B, C, H, W) image at the same size.
    """
    check_shape(disp, "B 1 H W", "disp")
    if image.shape[0] != disp.shape[0] or image.shape[-2:] != disp.shape[-2:]:
        raise ValueError(f"image {tuple(image.shape)} and disp {tuple(disp.shape)} differ")
    d = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy = (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def resize_like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Bilinear resize of (B, C, h, w) to ref's (H, W); a no-op when they match."""
    if x.shape[-2:] == ref.shape[-2:]:
        return x
    return F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=False)
