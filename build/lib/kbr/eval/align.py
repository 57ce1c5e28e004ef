"""Aligning scale-less predictions to ground truth.

- ``lsqr``: MiDaS least squares. Scale and shift are fitted on *disparity* (``a * pred + b ~ 1 / target``),
  then the aligned disparity is inverted back to depth.
- ``median``: median scaling in depth space (``median(target) / median(pred_depth)``).
- a fixed number ``s``: ``depth = s / pred`` (metric models: ``1``, stereo-trained KITTI models: 5.4).

These follow jspenmar/slowtv_monodepth ``src/core/evaluator.py`` (``align``, ``_align_lsqr``, ``_align_median``,
``scale``). Under ``protocol="kbr"`` least squares is solved as there: the raw 2x2 normal equations on float32
sums, degenerate only when their determinant is <= 0 (the caller then uses scale = shift = 0, so the
prediction collapses to min_depth), and a negative scale is applied as fitted. ``corrected`` uses
``fit_lsqr`` (centred, float64) and treats a constant prediction or a scale <= 0 as degenerate.
"""

from __future__ import annotations

import numpy as np

from kbr.eval.geometry import to_inv


class DegenerateAlignment(ValueError):
    """Raised when a least-squares fit is ill-posed (e.g. a constant prediction) or yields scale <= 0."""


def fit_lsqr(pred_disp: np.ndarray, target_disp: np.ndarray, rtol: float = 1e-9) -> tuple[float, float]:
    """Least-squares scale and shift: ``argmin_{a,b} sum (a * pred + b - target)^2``.

    Args:
        pred_disp: (N,) predicted disparity at valid pixels.
        target_disp: (N,) target disparity (``1 / depth``) at the same pixels.
        rtol: the fit is degenerate when the prediction's variance is below ``rtol * mean(pred)^2``.

    Returns:
        (scale, shift).

    Raises:
        DegenerateAlignment: fewer than 2 points, (numerically) constant prediction, non-finite or
            non-positive scale.
    """
    x = np.asarray(pred_disp, dtype=np.float64).ravel()
    y = np.asarray(target_disp, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"pred {x.shape} and target {y.shape} differ")
    if x.size < 2:
        raise DegenerateAlignment(f"least squares needs >= 2 points, got {x.size}")
    # Centred normal equations: better conditioned than the raw 2x2 system on large N.
    mx, my = x.mean(), y.mean()
    dx = x - mx
    var = float(np.dot(dx, dx)) / x.size
    if not np.isfinite(var) or var <= rtol * max(mx * mx, np.finfo(np.float64).tiny):
        raise DegenerateAlignment(f"prediction is constant over the valid pixels (var={var:.3g})")
    scale = float(np.dot(dx, y - my)) / x.size / var
    shift = float(my - scale * mx)
    if not (np.isfinite(scale) and np.isfinite(shift)):
        raise DegenerateAlignment(f"non-finite fit (scale={scale}, shift={shift})")
    if scale <= 0:
        raise DegenerateAlignment(f"fitted scale {scale:.3g} <= 0: prediction is anti-correlated with the target")
    return scale, shift


def fit_lsqr_kbr(pred_disp: np.ndarray, target_disp: np.ndarray) -> tuple[float, float]:
    """Least-squares scale and shift as the authors' evaluator solves them (``_align_lsqr``).

    ``A = [[sum x^2, sum x], [sum x, n]]`` and ``b = [sum x y, sum y]`` from float32 sums, ``x = inv(A) @ b``.

    Args:
        pred_disp: (N,) predicted disparity at valid pixels.
        target_disp: (N,) target disparity at the same pixels.

    Returns:
        (scale, shift); the scale may be negative (an anti-correlated prediction), as there.

    Raises:
        DegenerateAlignment: ``det(A) <= 0`` (the authors then use scale = shift = 0).
    """
    x = np.asarray(pred_disp, dtype=np.float32).ravel()
    y = np.asarray(target_disp, dtype=np.float32).ravel()
    if x.shape != y.shape:
        raise ValueError(f"pred {x.shape} and target {y.shape} differ")
    sx = float(x.sum())
    A = np.array([[float((x * x).sum()), sx], [sx, float(x.size)]])
    if not np.linalg.det(A) > 0:
        raise DegenerateAlignment("det of the normal equations <= 0 (a constant prediction)")
    scale, shift = (np.linalg.inv(A) @ np.array([float((x * y).sum()), float(y.sum())])).tolist()
    return float(scale), float(shift)


def nearly_constant(x: np.ndarray, rtol: float = 1e-9) -> bool:
    """True when ``x``'s variance is below ``rtol * mean(x)^2`` (``fit_lsqr``'s degenerate test)."""
    x = np.asarray(x, dtype=np.float64).ravel()
    if x.size < 2:
        return True
    var = float(np.var(x))
    return not np.isfinite(var) or var <= rtol * max(float(x.mean()) ** 2, np.finfo(np.float64).tiny)


def fit_median(pred_depth: np.ndarray, target_depth: np.ndarray) -> float:
    """Median scaling factor ``median(target) / median(pred)`` in depth space.

    Args:
        pred_depth: (N,) predicted depth (positive) at valid pixels.
        target_depth: (N,) target depth at the same pixels.

    Raises:
        DegenerateAlignment: empty input or a non-positive prediction median.
    """
    if np.size(pred_depth) == 0:
        raise DegenerateAlignment("median scaling on an empty set")
    mp = float(np.median(pred_depth))
    if not mp > 0:
        raise DegenerateAlignment(f"prediction median {mp} <= 0")
    return float(np.median(target_depth)) / mp


def parse_align(mode: str | float) -> str | float:
    """Normalise an alignment spec: ``lsqr``, ``median``, ``none`` (= scale 1) or a positive float scale."""
    if isinstance(mode, (int, float)):
        value = float(mode)
    else:
        if mode in ("lsqr", "median"):
            return mode
        if mode == "none":
            return 1.0
        try:
            value = float(mode)
        except ValueError:
            raise ValueError(f"--align {mode!r}: choose lsqr, median, none or a positive number") from None
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"fixed alignment scale must be a positive number, got {mode!r}")
    return value


def align(pred_disp: np.ndarray, target_depth: np.ndarray, mask: np.ndarray, mode: str | float,
          protocol: str = "corrected") -> tuple[np.ndarray, float, float]:
    """Align a disparity map to the target and return depth.

    Args:
        pred_disp: (H, W) predicted (scale-less) disparity, resized to the target.
        target_depth: (H, W) target depth in metres.
        mask: (H, W) bool, pixels used to fit the alignment (valid depth, ``pred > 0``).
        mode: ``lsqr``, ``median`` or a fixed float scale (see ``parse_align``).
        protocol: ``corrected`` (``fit_lsqr``) or ``kbr`` (``fit_lsqr_kbr`` on the disparity recovered from the
            prediction's depth, as the authors' evaluator computes it).

    Returns:
        (depth (H, W) float32 with 0 where the aligned disparity is not positive, scale, shift).

    Raises:
        DegenerateAlignment: the fit is ill-posed (see ``fit_lsqr`` / ``fit_lsqr_kbr`` / ``fit_median``).
    """
    mode = parse_align(mode)
    if mode == "lsqr" and protocol == "kbr":
        disp = to_inv(to_inv(pred_disp))  # the evaluator fits 1 / (1 / disparity)
        scale, shift = fit_lsqr_kbr(disp[mask], to_inv(target_depth[mask]))
        return to_inv(np.float32(scale) * disp + np.float32(shift)), scale, shift
    if mode == "lsqr":
        scale, shift = fit_lsqr(pred_disp[mask], to_inv(target_depth[mask]))
        return to_inv(scale * pred_disp + shift), scale, shift
    depth = to_inv(pred_disp)
    if mode == "median":
        scale = fit_median(depth[mask], target_depth[mask])
    else:
        scale = float(mode)
    return depth * np.float32(scale), scale, 0.0
