"""Colour maps for depth/disparity maps (matplotlib, imported lazily)."""

from __future__ import annotations

import numpy as np


def colourise(disp: np.ndarray, cmap: str = "turbo", vmin: float | None = None, vmax: float | None = None,
              percentile: float = 95.0) -> np.ndarray:
    """Colour a disparity map: near (high disparity) is warm.

    Args:
        disp: (H, W) disparity; non-finite or non-positive pixels are drawn black.
        cmap: matplotlib colour map name.
        vmin: value mapped to the bottom of the colour map (default 0).
        vmax: value mapped to the top (default the ``percentile`` of valid values, robust to outliers).
        percentile: see ``vmax``.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    import matplotlib

    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"disp must be (H, W), got {disp.shape}")
    valid = np.isfinite(disp) & (disp > 0)
    lo = 0.0 if vmin is None else vmin
    hi = vmax if vmax is not None else (float(np.percentile(disp[valid], percentile)) if valid.any() else 1.0)
    x = np.clip((np.where(valid, disp, lo) - lo) / max(hi - lo, 1e-12), 0, 1)
    rgb = (matplotlib.colormaps[cmap](x)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb
