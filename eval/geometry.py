"""Camera helpers: intrinsics, disparity <-> depth, the evaluator's map resize, back-projection, evaluation crops."""

from __future__ import annotations

import numpy as np


def pad_K(K: np.ndarray) -> np.ndarray:
    """Pad intrinsics to homogeneous form.

    Args:
        K: (3, 3) or (4, 4) intrinsics, or a batch (..., 3, 3).

    Returns:
        (..., 4, 4) float32 intrinsics with ``K[..., 3, 3] = 1``.
    """
    K = np.asarray(K, dtype=np.float32)
    if K.shape[-2:] == (4, 4):
        return K.copy()
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be (..., 3, 3) or (..., 4, 4), got {K.shape}")
    out = np.zeros(K.shape[:-2] + (4, 4), dtype=np.float32)
    out[..., :3, :3] = K
    out[..., 3, 3] = 1
    return out


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Build a (4, 4) float32 intrinsics matrix from focal lengths and principal point (pixels)."""
    return pad_K(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32))


def resize_K(K: np.ndarray, old_hw: tuple[int, int], new_hw: tuple[int, int]) -> np.ndarray:
    """Rescale intrinsics for an image resized from ``old_hw`` to ``new_hw`` (pixel-corner convention).

    Args:
        K: (..., 4, 4) intrinsics at ``old_hw``.
        old_hw: (H, W) of the original image.
        new_hw: (H', W') of the resized image.

    Returns:
        (..., 4, 4) intrinsics at ``new_hw``.
    """
    K = pad_K(K)
    sy, sx = new_hw[0] / old_hw[0], new_hw[1] / old_hw[1]
    K[..., 0, :3] *= sx
    K[..., 1, :3] *= sy
    return K


def to_inv(x: np.ndarray) -> np.ndarray:
    """Invert depth <-> disparity elementwise, mapping non-positive values to 0 (invalid).

    Args:
        x: (...) depth or disparity.

    Returns:
        (...) float32 with ``1/x`` where ``x > 0`` and 0 elsewhere.
    """
    x = np.asarray(x, dtype=np.float32)
    out = np.zeros_like(x)
    pos = x > 0
    out[pos] = 1.0 / x[pos]
    return out


def _linear_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV's INTER_LINEAR taps along one axis: source indices (i0, i1) and float32 weights (w0, w1).

    Output pixel ``d`` samples ``(d + 0.5) * n_in / n_out - 0.5`` (pixel centres aligned), cast to float32 and split
    into its floor and fraction; a sample left of the first pixel or right of the last takes that pixel alone
    (``resize.cpp`` ``resizeGeneric``: ``fx = 0``). Whatever the scale, each output reads two source pixels: no
    antialiasing filter widens when the map shrinks.
    """
    f = ((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5).astype(np.float32)
    i0 = np.floor(f).astype(np.int64)
    f = (f - i0).astype(np.float32)
    before, after = i0 < 0, i0 >= n_in - 1
    f[before | after] = 0
    i0 = np.clip(i0, 0, n_in - 1)
    return i0, np.minimum(i0 + 1, n_in - 1), (np.float32(1) - f).astype(np.float32), f


def resize_linear(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a (h, w) map to (H, W) as ``cv2.resize(x, (W, H), interpolation=cv2.INTER_LINEAR)`` on float32.

    The arithmetic of OpenCV's own code path: a horizontal then a vertical two-tap pass in float32, and an exact
    halving of both sides as the 2x2 mean (OpenCV switches INTER_LINEAR to its fast INTER_AREA there, which gives
    the same values). It agrees with OpenCV's own path to one float32 ulp, is identical on the exact halving, and
    within about 2e-5 (relative) of the Intel IPP routine that OpenCV's wheels call for other float resizes. Unlike
    PIL's bilinear filter it never antialiases: a map shrunk by 2 averages 2x2 pixels, not 4x4.

    Args:
        x: (h, w) float map.
        hw: the output (H, W).

    Returns:
        (H, W) float32.
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"expected an (h, w) map, got {x.shape}")
    (h, w), (H, W) = x.shape, (int(hw[0]), int(hw[1]))
    if H < 1 or W < 1:
        raise ValueError(f"cannot resize to {H}x{W}")
    if (h, w) == (H, W):
        return x
    if (h, w) == (2 * H, 2 * W):
        return ((x[0::2, 0::2] + x[0::2, 1::2]) + (x[1::2, 0::2] + x[1::2, 1::2])) * np.float32(0.25)
    c0, c1, a0, a1 = _linear_taps(w, W)
    rows = x[:, c0] * a0 + x[:, c1] * a1
    r0, r1, b0, b1 = _linear_taps(h, H)
    return (rows[r0] * b0[:, None] + rows[r1] * b1[:, None]).astype(np.float32)


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Back-project a depth map into a camera-frame point cloud.

    Pixel (u, v) is the pixel centre at integer coordinates, as in OpenCV/KBR: ``X = d K^-1 [u, v, 1]^T``.

    Args:
        depth: (H, W) depth in metres (z-depth, not ray length).
        K: (4, 4) or (3, 3) intrinsics.
        mask: optional (H, W) bool; only these pixels are returned.

    Returns:
        (N, 3) float64 points, N = ``mask.sum()`` (or H*W).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    K = pad_K(K).astype(np.float64)
    h, w = depth.shape
    v, u = np.indices((h, w))
    if mask is None:
        mask = np.ones((h, w), dtype=bool)
    elif mask.shape != depth.shape:
        raise ValueError(f"mask {mask.shape} does not match depth {depth.shape}")
    u, v, d = u[mask].astype(np.float64), v[mask].astype(np.float64), depth[mask].astype(np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    return np.stack([x * d, y * d, d], axis=1)


def eigen_crop(h: int, w: int) -> np.ndarray:
    """The Garg/Eigen crop used on KITTI: rows [0.4081, 0.9919) and columns [0.0359, 0.9641) of the image.

    Returns:
        (H, W) bool mask, True inside the crop.
    """
    top, bottom = int(0.40810811 * h), int(0.99189189 * h)
    left, right = int(0.03594771 * w), int(0.96405229 * w)
    mask = np.zeros((h, w), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def nyud_crop(h: int, w: int) -> np.ndarray:
    """The NYUD-v2 border crop (rows 45:471, columns 41:601 at 480x640), scaled to other sizes.

    The labelled NYUD images carry a white border with no valid depth; every NYUD benchmark drops it.

    Returns:
        (H, W) bool mask, True inside the crop.
    """
    mask = np.zeros((h, w), dtype=bool)
    mask[round(45 * h / 480):round(471 * h / 480), round(41 * w / 640):round(601 * w / 640)] = True
    return mask


CROPS = {"eigen": eigen_crop, "nyud": nyud_crop}


def crop_mask(name: str, h: int, w: int) -> np.ndarray | None:
    """Look up an evaluation crop by name (``eigen``, ``nyud``, ``none``); None for ``none``."""
    if name == "none":
        return None
    if name not in CROPS:
        raise ValueError(f"unknown crop {name!r}: choose eigen, nyud or none")
    return CROPS[name](h, w)
