"""Which K a video's frames get in the index: an accepted COLMAP result, else the dataset's default.

Pure but for reading the stage's stored result; no pycolmap.
"""

from __future__ import annotations

from pathlib import Path

from kbr.curate.intrinsics.camera import DISTORTION, scale_intrinsics
from kbr.curate.intrinsics.estimate import read_result
from kbr.curate.status import OK

CRIBS_K = (650.0, 650.0, 640.0, 360.0, 1280, 720)  # fx, fy, cx, cy at width, height: CribsTV's fixed camera


def default_k(kind: str, width: int | None, height: int | None) -> tuple:
    """(fx, fy, cx, cy, k_source) at the stored size: CribsTV's fixed camera, else unknown (nulls).

    `CRIBS_K` is one camera with square pixels (fx = fy) at 1280x720, the size CribsTV was curated at (see
    docs/curating.md, "CribsTV shots"). Footage of another shape is that camera seen at another size, not a
    camera with stretched pixels: the focal length follows the longer side (a portrait 720x1280 clip gets
    650 px, a 720x528 one 365.6 px for both fx and fy) and the principal point stays at the centre of the
    frame. The stored frames have square pixels unless the source says otherwise, and the probe records no
    sample aspect ratio, so fx = fy here.
    """
    if kind != "cribstv" or not width or not height:
        return None, None, None, None, None
    fx, fy, cx, cy, w0, h0 = CRIBS_K
    scale = max(width, height) / max(w0, h0)
    return fx * scale, fy * scale, cx * width / w0, cy * height / h0, "default"


def camera(root: Path, dataset: str, kind: str, video_id: str, width: int | None, height: int | None) -> dict:
    """K at the stored size and its provenance, plus the stage's outcome (``k_status``, ``k_error``, ...).

    Args:
        root: the data root.
        dataset: the dataset name (manifest stem).
        kind: ``slowtv`` or ``cribstv`` (which default K applies).
        video_id: the video.
        width: stored frame width (None: unknown, K stays null).
        height: stored frame height.
    """
    fx, fy, cx, cy, source = default_k(kind, width, height)
    cam = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "k_source": source, "camera_model": None,
           "k_status": None, "k_error": None, "k_registered": None, **dict.fromkeys(DISTORTION)}
    res = read_result(root, dataset, video_id)
    if not res or not width or not height:
        return cam
    cam.update(k_status=res.get("status"), k_error=res.get("error"), k_registered=res.get("n_registered"))
    if res.get("status") == OK and res.get("k_source") == "colmap":
        k = scale_intrinsics(res, (res["width"], res["height"]), (width, height))
        cam.update({name: k[name] for name in ("fx", "fy", "cx", "cy", "camera_model", *DISTORTION)},
                   k_source="colmap")
    return cam
