"""Camera parameters from COLMAP: splitting a model's parameter vector, rescaling, and plausibility checks.

K is only ever built from fx, fy, cx, cy; distortion terms stay in their own keys (`K_matrix`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:  # (numpy is imported where it is used: `kbr curate --help` goes without it)
    import numpy as np


class Acceptance(Protocol):
    """The acceptance limits `check_camera` reads (`curate.intrinsics.plan.IntrinsicsParams` has them)."""

    min_registered: int
    min_registered_frac: float
    fov_deg: tuple[float, float]
    max_aspect: float
    max_reproj_px: float

# Names of each camera model's parameters, in COLMAP's order.
PARAM_NAMES = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}
DISTORTION = ("k1", "k2", "p1", "p2")


def split_params(model: str, params: tuple[float, ...] | list[float]) -> dict:
    """COLMAP's parameter vector as named pixel/distortion values.

    Returns:
        ``{fx, fy, cx, cy, k1, k2, p1, p2}``; a single focal length fills both fx and fy, a distortion term
        the model lacks is 0.0.
    """
    names = PARAM_NAMES[model]
    if len(params) != len(names):
        raise ValueError(f"{model} has {len(names)} parameters, got {len(params)}")
    v = dict(zip(names, (float(p) for p in params)))
    if "f" in v:
        v["fx"] = v["fy"] = v.pop("f")
    return {k: v.get(k, 0.0) for k in ("fx", "fy", "cx", "cy", *DISTORTION)}


def scale_intrinsics(k: dict, from_size: tuple[int, int], to_size: tuple[int, int]) -> dict:
    """Rescale fx, cx by the width ratio and fy, cy by the height ratio (COLMAP's corner-origin convention).

    Distortion terms live in normalised coordinates and are unchanged.
    """
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    return {**k, "fx": k["fx"] * sx, "cx": k["cx"] * sx, "fy": k["fy"] * sy, "cy": k["cy"] * sy}


def fov_deg(f_px: float, side_px: float) -> float:
    """Field of view in degrees across a side of `side_px` pixels for focal length `f_px`."""
    return math.degrees(2 * math.atan(side_px / (2 * f_px)))


def check_camera(k: dict, size: tuple[int, int], n_registered: int, n_images: int, mean_reproj_px: float,
                 params: Acceptance) -> tuple[str, str | None]:
    """Accept or reject one reconstruction.

    Args:
        k: named intrinsics (`split_params`) at image size `size`.
        size: image (width, height), pixels.
        n_registered: registered frames.
        n_images: frames in the window.
        mean_reproj_px: mean reprojection error, pixels.
        params: the acceptance thresholds.

    Returns:
        ``(status, error)``: ``("ok", None)`` or a failure class with the reason.
    """
    import numpy as np

    need = max(params.min_registered, math.ceil(params.min_registered_frac * n_images))
    if n_registered < need:
        return "too_few_registered", f"{n_registered}/{n_images} frames registered, need {need}"
    w, h = size
    f_long = k["fx"] if w >= h else k["fy"]
    if not (np.isfinite(f_long) and f_long > 0):
        return "implausible_focal", f"focal length {f_long}"
    fov = fov_deg(f_long, max(w, h))
    lo, hi = params.fov_deg
    if not lo <= fov <= hi:
        return "implausible_focal", f"f = {f_long:.1f} px gives a {fov:.1f} deg field of view, outside [{lo}, {hi}]"
    if abs(k["fx"] / k["fy"] - 1) > params.max_aspect:
        return "implausible_focal", f"fx/fy = {k['fx'] / k['fy']:.3f}"
    if not mean_reproj_px <= params.max_reproj_px:
        return "high_reproj_error", f"mean reprojection error {mean_reproj_px:.2f} px > {params.max_reproj_px}"
    return "ok", None


def K_matrix(result: dict) -> np.ndarray | None:  # K is the field's name
    """(3, 3) float64 intrinsics from a result; the skew slot is always 0. None when the result has no K."""
    import numpy as np

    if result.get("fx") is None:
        return None
    return np.array([[result["fx"], 0.0, result["cx"]], [0.0, result["fy"], result["cy"]], [0.0, 0.0, 1.0]])
