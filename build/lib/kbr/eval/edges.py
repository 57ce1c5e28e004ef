"""Depth-boundary metrics of SYNS-Patches (IBIMS-1, Koch et al. 2018), as the KBR evaluation computes them.

The definitions are those of jspenmar/slowtv_monodepth ``src/core/metrics.py`` ``metrics_ibims``, with the
predicted edges found as its ``src/tools/geometry.py`` ``extract_edges(pred, preprocess='log', sigma=1)``
does: the Canny detector of scikit-image (``skimage.feature.canny``) on the log of the predicted depth.
``canny`` below reimplements that detector with numpy and scipy (no scikit-image dependency); the tests check
it pixel for pixel against scikit-image when it is installed.

Keys: ``edge_acc`` (px, lower is better): mean distance from the predicted edges that lie within 10 px of a
target edge to the nearest target edge; ``edge_comp`` (px, lower is better): mean distance from the target
edges to the nearest predicted edge; both are 10 when no predicted edge lies within 10 px of a target edge.
``dir_acc``, ``dir_under``, ``dir_over`` (%): the share of pixels where prediction and target agree on being
nearer than 10 m, where only the prediction is (under-estimated), and where only the target is.
"""

from __future__ import annotations

import numpy as np

EDGE_KEYS = ("edge_acc", "edge_comp", "dir_acc", "dir_under", "dir_over")
TH_EDGES_PX = 10
TH_DIR_M = 10.0


def _gaussian(image: np.ndarray, sigma: float) -> np.ndarray:
    """``skimage.filters.gaussian(image, sigma, mode='constant', cval=0)``: scipy's filter, truncate 4."""
    from scipy import ndimage

    return ndimage.gaussian_filter(image, sigma, mode="constant", cval=0.0, truncate=4.0)


def canny(image: np.ndarray, sigma: float = 1.0, low: float = 0.1, high: float = 0.2) -> np.ndarray:
    """Canny edges of a float image, as ``skimage.feature.canny(image, sigma)`` computes them (no mask).

    Gaussian smoothing (zero padding, renormalised by the smoothed all-ones image), Sobel gradients,
    non-maximum suppression with bilinear interpolation along the gradient, then hysteresis: the 8-connected
    runs of local maxima at or above ``low`` that contain one at or above ``high``. The outermost pixel ring is
    never an edge.

    Args:
        image: (H, W) float image (the authors pass float32 log depth).
        sigma: the Gaussian's standard deviation.
        low: the lower hysteresis threshold on the gradient magnitude (absolute, as for float images).
        high: the upper threshold.

    Returns:
        (H, W) bool edge map.
    """
    from scipy import ndimage

    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"canny needs a 2-D image, got {image.shape}")
    dtype = np.float32 if image.dtype in (np.float16, np.float32) else np.float64
    image = image.astype(dtype, copy=False)
    bleed = _gaussian(np.ones(image.shape, dtype), sigma) + np.finfo(dtype).eps
    smoothed = _gaussian(image, sigma) / bleed
    isobel = ndimage.sobel(smoothed, axis=0)
    jsobel = ndimage.sobel(smoothed, axis=1)
    magnitude = np.sqrt(isobel * isobel + jsobel * jsobel)
    inner = np.zeros(image.shape, bool)
    inner[1:-1, 1:-1] = True
    maxima = _nonmax_bilinear(isobel, jsobel, magnitude, inner & (magnitude >= low))
    low_mask = maxima
    labels, count = ndimage.label(low_mask, np.ones((3, 3), bool))
    if count == 0:
        return low_mask
    good = np.zeros(count + 1, bool)
    good[np.unique(labels[low_mask & (magnitude >= high)])] = True
    good[0] = False
    return good[labels]


def _nonmax_bilinear(isobel: np.ndarray, jsobel: np.ndarray, magnitude: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Local maxima of ``magnitude`` along the gradient, comparing with the two neighbours interpolated there.

    The gradient direction picks one of four sectors; in each, the magnitude is interpolated between the two
    pixels the gradient line passes on either side (scikit-image's ``_nonmaximum_suppression_bilinear``). A pixel
    is kept when it is at least as large as both interpolated neighbours. ``cand`` must exclude the border.
    """
    out = np.zeros(magnitude.shape, bool)
    # the interpolation is done in double precision, as scikit-image's Cython does (it decides ties on plateaus)
    isobel, jsobel, magnitude = (np.asarray(a, np.float64) for a in (isobel, jsobel, magnitude))
    ai, aj = np.abs(isobel), np.abs(jsobel)
    same = ((isobel >= 0) & (jsobel >= 0)) | ((isobel <= 0) & (jsobel <= 0))  # gradient in sectors 1 and 3
    opp = ((isobel <= 0) & (jsobel >= 0)) | ((isobel >= 0) & (jsobel <= 0))  # sectors 2 and 4
    done = np.zeros(magnitude.shape, bool)
    m = magnitude
    # (selector, weight numerator/denominator, neighbour offsets (di, dj) on the + side: straight, diagonal)
    sectors = (
        (same & (ai >= aj), aj, ai, ((1, 0), (1, 1))),  # 0-45 degrees
        (same & (ai <= aj), ai, aj, ((0, 1), (1, 1))),  # 45-90
        (opp & (ai <= aj), ai, aj, ((0, 1), (-1, 1))),  # 90-135
        (opp & (ai >= aj), aj, ai, ((-1, 0), (-1, 1))),  # 135-180
    )
    for sel, num, den, ((si, sj), (di, dj)) in sectors:
        pts = cand & sel & ~done
        done |= cand & sel
        r, c = np.nonzero(pts)
        if not len(r):
            continue
        w = num[r, c] / den[r, c]
        here = m[r, c]
        plus = m[r + di, c + dj] * w + m[r + si, c + sj] * (1 - w) <= here
        minus = m[r - di, c - dj] * w + m[r - si, c - sj] * (1 - w) <= here
        out[r, c] = plus & minus
    return out


def edge_metrics(pred: np.ndarray, target: np.ndarray, edges: np.ndarray, valid: np.ndarray | None = None) -> dict[
        str, float]:
    """EdgeAcc, EdgeComp and the directional accuracies of one image.

    Args:
        pred: (H, W) aligned predicted depth (clipped to the depth range, so > 0).
        target: (H, W) target depth, 0 = invalid.
        edges: (H, W) bool target edges that are valid pixels (the edge mask and the valid mask).
        valid: (H, W) bool pixels the directional accuracies count; None = every pixel, as the authors.

    Returns:
        A dict with ``EDGE_KEYS``.
    """
    from scipy import ndimage

    edges = np.asarray(edges, bool)
    dir_err = (pred <= TH_DIR_M).astype(np.int8) - (target <= TH_DIR_M).astype(np.int8)
    if valid is not None:
        dir_err = dir_err[valid]
    d_target = ndimage.distance_transform_edt(~edges)  # distance of each pixel to the nearest target edge
    log_pred = np.log(np.maximum(pred, np.finfo(np.float32).eps)).astype(pred.dtype) * (pred > 0)
    pred_edges = canny(log_pred, sigma=1.0)
    d_pred = ndimage.distance_transform_edt(~pred_edges)  # distance of each pixel to the nearest predicted edge
    near = pred_edges & (d_target < TH_EDGES_PX)
    found = bool(near.any())
    return {
        "edge_acc": float(d_target[near].mean()) if found else float(TH_EDGES_PX),
        "edge_comp": float(d_pred[edges].mean()) if found else float(TH_EDGES_PX),
        "dir_acc": 100.0 * float(np.mean(dir_err == 0)),
        "dir_under": 100.0 * float(np.mean(dir_err == 1)),
        "dir_over": 100.0 * float(np.mean(dir_err == -1)),
    }
