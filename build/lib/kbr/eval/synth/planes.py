"""Planes with exact depth: the eval demo's and the eval tests' scene.

A ground plane, a back wall and a fronto-parallel board, checker-textured and fogged, seen by a pinhole camera
with known K that slides sideways, so every pixel's depth is exact. Numpy only.
"""

from __future__ import annotations

import numpy as np

HORIZON = 0.45  # horizon row as a fraction of the height
CAM_HEIGHT_M = 1.5


def _intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(4, 4) float32 intrinsics, as ``eval.geometry.intrinsics`` builds them."""
    K = np.zeros((4, 4), dtype=np.float32)
    K[:3, :3] = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)
    K[3, 3] = 1
    return K


def render_scene(n: int = 6, hw: tuple[int, int] = (96, 320), seed: int = 0) -> tuple[np.ndarray, np.ndarray,
                                                                                       np.ndarray]:
    """Render ``n`` frames of the plane scene, the camera sliding sideways.

    Args:
        n: number of frames.
        hw: (H, W) image size.
        seed: varies the wall/board distances and the texture phase.

    Returns:
        (images (N, H, W, 3) uint8, depth (N, H, W) float32 metres (all valid), K (N, 4, 4)).
    """
    rng = np.random.default_rng(seed)
    h, w = hw
    f = 0.8 * w
    K = _intrinsics(f, f, (w - 1) / 2, HORIZON * h)
    v, u = np.indices((h, w), dtype=np.float64)
    rx, ry = (u - K[0, 2]) / f, (v - K[1, 2]) / f  # ray directions with z = 1
    images, depths = [], []
    for i in range(n):
        wall_z = rng.uniform(12.0, 30.0)
        board_z, board_x = rng.uniform(3.0, 8.0), rng.uniform(-1.5, 1.5)
        cam_x = 0.4 * i
        z = np.full((h, w), wall_z)
        ground = ry > 1e-6
        z = np.where(ground, np.minimum(z, CAM_HEIGHT_M / np.where(ground, ry, 1.0)), z)
        bx, by = rx * board_z + cam_x, ry * board_z
        board = (np.abs(bx - board_x) < 1.0) & (by > -1.2) & (by < CAM_HEIGHT_M) & (board_z < z)
        z = np.where(board, board_z, z)
        X, Y = rx * z + cam_x, ry * z
        on_ground = np.isclose(Y, CAM_HEIGHT_M) & ~board
        a = np.where(on_ground, X, X) * 2.0
        b = np.where(on_ground, z, Y) * 2.0
        checker = ((np.floor(a) + np.floor(b)) % 2).astype(np.float64)
        base = np.where(board[..., None], [200, 80, 60], np.where(on_ground[..., None], [90, 140, 70], [120, 130, 190]))
        shade = 0.55 + 0.45 * checker[..., None]
        fog = np.exp(-z / 60.0)[..., None]
        img = base * shade * fog + 200 * (1 - fog)
        images.append(np.clip(img, 0, 255).astype(np.uint8))
        depths.append(z.astype(np.float32))
    return np.stack(images), np.stack(depths), np.stack([K] * n)
