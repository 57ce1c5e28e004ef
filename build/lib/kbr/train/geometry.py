"""Camera geometry for view synthesis: poses, intrinsics bookkeeping and warping (kornia underneath).

Conventions: pixel centres sit at integer coordinates (kornia's meshgrid), so an image of width ``W``
spans ``[-0.5, W - 0.5]``; resizing by ``s`` maps ``u -> (u + 0.5) * s - 0.5``. Cameras look down +z,
x right, y down. ``T_ts`` maps points from the target camera's frame into the support camera's frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.geometry.camera import project_points
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from kornia.geometry.depth import depth_to_3d_v2
from kornia.geometry.linalg import transform_points

from kbr.train.checks import check_shape


def pose_vec_to_mat(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """Rigid transform from an axis-angle rotation and a translation.

    Args:
        axis_angle: (B, 3) rotation vector (radians).
        translation: (B, 3).

    Returns:
        (B, 4, 4) transform ``[R | t; 0 0 0 1]``.
    """
    check_shape(axis_angle, "B 3", "axis_angle")
    check_shape(translation, f"{axis_angle.shape[0]} 3", "translation")
    R = axis_angle_to_rotation_matrix(axis_angle)
    top = torch.cat([R, translation[..., None]], dim=-1)
    bottom = torch.zeros_like(top[:, :1])
    bottom[..., 3] = 1
    return torch.cat([top, bottom], dim=1)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of a batch of rigid transforms (B, 4, 4), using R^T rather than a general inverse."""
    check_shape(T, "B 4 4", "T")
    R, t = T[:, :3, :3], T[:, :3, 3:]
    Rt = R.transpose(1, 2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    return torch.cat([top, T[:, 3:]], dim=1)


def scale_intrinsics(K: torch.Tensor, sx: float | torch.Tensor, sy: float | torch.Tensor) -> torch.Tensor:
    """Intrinsics after resizing the image by (sx, sy) with half-pixel centres.

    Args:
        K: (*, 3, 3) pixel intrinsics.
        sx: new_width / old_width.
        sy: new_height / old_height.

    Returns:
        (*, 3, 3): ``fx*sx, fy*sy, (cx+0.5)*sx-0.5, (cy+0.5)*sy-0.5``.
    """
    check_shape(K, "* 3 3", "K")
    K = K.clone()
    K[..., 0, 0] = K[..., 0, 0] * sx
    K[..., 0, 1] = K[..., 0, 1] * sx
    K[..., 1, 1] = K[..., 1, 1] * sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def crop_intrinsics(K: torch.Tensor, x0: float, y0: float) -> torch.Tensor:
    """Intrinsics after cropping the image at top-left pixel (x0, y0): (*, 3, 3)."""
    check_shape(K, "* 3 3", "K")
    K = K.clone()
    K[..., 0, 2] = K[..., 0, 2] - x0
    K[..., 1, 2] = K[..., 1, 2] - y0
    return K


def flip_intrinsics(K: torch.Tensor, width: int) -> torch.Tensor:
    """Intrinsics after a horizontal flip of an image ``width`` pixels wide (u -> W - 1 - u): (*, 3, 3)."""
    check_shape(K, "* 3 3", "K")
    K = K.clone()
    K[..., 0, 2] = width - 1 - K[..., 0, 2]
    return K


def intrinsics_matrix(fx: torch.Tensor, fy: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) pinhole matrices from (B,) focal lengths and principal points, differentiable."""
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [torch.stack([fx, zero, cx], -1), torch.stack([zero, fy, cy], -1), torch.stack([zero, zero, one], -1)]
    return torch.stack(rows, dim=-2)


def pixel_coords_to_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (*, 2) to grid_sample's [-1, 1] with align_corners=False."""
    gx = (2 * uv[..., 0] + 1) / width - 1
    gy = (2 * uv[..., 1] + 1) / height - 1
    return torch.stack([gx, gy], dim=-1)


def reproject(depth: torch.Tensor, T_ts: torch.Tensor, K: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor,
                                                                                                   torch.Tensor]:
    """Where each target pixel lands in the support view.

    Args:
        depth: (B, 1, H, W) target depth.
        T_ts: (B, 4, 4) target-to-support transform.
        K: (B, 3, 3) intrinsics shared by both views.
        eps: minimum depth in front of the support camera.

    Returns:
        (grid (B, H, W, 2) for grid_sample, valid (B, 1, H, W) bool: in front of the camera and inside the image).
    """
    check_shape(depth, "B 1 H W", "depth")
    B, _, H, W = depth.shape
    check_shape(T_ts, f"{B} 4 4", "T_ts")
    check_shape(K, f"{B} 3 3", "K")
    pts = depth_to_3d_v2(depth[:, 0], K)  # (B, H, W, 3)
    pts = transform_points(T_ts, pts.reshape(B, H * W, 3))
    z = pts[..., 2:3]
    front = z > eps
    pts = torch.cat([pts[..., :2], torch.where(front, z, torch.full_like(z, eps))], dim=-1)
    uv = project_points(pts, K[:, None].expand(B, H * W, 3, 3))
    grid = pixel_coords_to_grid(uv, H, W).reshape(B, H, W, 2)
    inside = (grid.abs() <= 1).all(dim=-1)
    valid = (front.reshape(B, H, W) & inside)[:, None]
    return grid, valid


def warp(support: torch.Tensor, depth: torch.Tensor, T_ts: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor,
                                                                                                  torch.Tensor]:
    """Synthesise the target view from a support image (inverse warping with bilinear sampling).

    Args:
        support: (B, C, H, W) support image.
        depth: (B, 1, H, W) target depth.
        T_ts: (B, 4, 4) target-to-support transform.
        K: (B, 3, 3) intrinsics.

    Returns:
        (warped (B, C, H, W), valid (B, 1, H, W) bool).
    """
    check_shape(support, "B C H W", "support")
    if support.shape[0] != depth.shape[0] or support.shape[-2:] != depth.shape[-2:]:
        raise ValueError(f"support {tuple(support.shape)} and depth {tuple(depth.shape)} differ in batch or size")
    grid, valid = reproject(depth, T_ts, K)
    out = F.grid_sample(support, grid.to(support.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return out, valid
