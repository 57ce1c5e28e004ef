"""Colour maps for disparity maps, and a labelled colour bar (matplotlib and Pillow, imported lazily).

By default each map is scaled to robust percentiles of its own valid disparity, the 5th to the 95th: the
authors' visualiser (slowtv_monodepth ``src/utils/viz.py`` ``rgb_from_disp``) and monodepth2's
(``test_simple.py``) both cut the top at the 95th percentile (from 0 and from the minimum respectively); the 5th
in place of the minimum keeps one far outlier from flattening the rest. A fixed range (``vmin``/``vmax``; ``kbr
eval predict --viz-range LO:HI``) makes maps comparable with each other.
"""

from __future__ import annotations

import numpy as np

PERCENTILES = (5.0, 95.0)


def disparity_range(disp: np.ndarray, vmin: float | None = None, vmax: float | None = None,
                    percentiles: tuple[float, float] = PERCENTILES) -> tuple[float, float]:
    """The (lo, hi) a map is coloured over: ``vmin``/``vmax`` where given, else percentiles of its valid pixels."""
    disp = np.asarray(disp, dtype=np.float32)
    valid = disp[np.isfinite(disp) & (disp > 0)]
    lo = vmin if vmin is not None else (float(np.percentile(valid, percentiles[0])) if valid.size else 0.0)
    hi = vmax if vmax is not None else (float(np.percentile(valid, percentiles[1])) if valid.size else 1.0)
    if hi <= lo:  # a constant map: centre it in the colour map
        lo, hi = lo - 0.5 * max(abs(lo), 1e-6), hi + 0.5 * max(abs(hi), 1e-6)
    return lo, hi


def colourise(disp: np.ndarray, cmap: str = "turbo", vmin: float | None = None, vmax: float | None = None,
              percentiles: tuple[float, float] = PERCENTILES) -> np.ndarray:
    """Colour a disparity map: near (high disparity) is warm.

    Args:
        disp: (H, W) disparity; non-finite or non-positive pixels are drawn black.
        cmap: matplotlib colour map name.
        vmin: value mapped to the bottom of the colour map (default: the lower percentile of the valid values).
        vmax: value mapped to the top (default: the upper percentile).
        percentiles: the robust range used where ``vmin``/``vmax`` are not given (default 5th and 95th).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    import matplotlib

    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"disp must be (H, W), got {disp.shape}")
    valid = np.isfinite(disp) & (disp > 0)
    lo, hi = disparity_range(disp, vmin, vmax, percentiles)
    x = np.clip((np.where(valid, disp, lo) - lo) / (hi - lo), 0, 1)
    rgb = (matplotlib.colormaps[cmap](x)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def colour_bar(height: int, lo: float, hi: float, cmap: str = "turbo", width: int = 64, label: str = "disp"
               ) -> np.ndarray:
    """A (height, width, 3) uint8 vertical colour bar, ``hi`` at the top, labelled with its ends and middle.

    ``label`` names the values: ``disp`` (the default) is the scaled disparity the prediction NPZ holds (near = high =
    warm); ``eval.panel`` passes ``disp 1/m`` and ``AbsRel %``.
    """
    import matplotlib
    from PIL import Image, ImageDraw

    ramp = np.linspace(1.0, 0.0, max(height, 2))[:, None].repeat(12, axis=1)
    bar = (matplotlib.colormaps[cmap](ramp)[..., :3] * 255).astype(np.uint8)
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    canvas.paste(Image.fromarray(bar), (2, 0))
    draw = ImageDraw.Draw(canvas)
    for frac, value in ((0.0, hi), (0.5, 0.5 * (lo + hi)), (1.0, lo)):
        y = int(round(frac * (height - 10)))
        draw.text((16, y), f"{value:.3g}", fill=(0, 0, 0))
    if height >= 60 and label:
        draw.text((16, int(round(0.25 * (height - 10)))), label, fill=(90, 90, 90))
    return np.asarray(canvas)
