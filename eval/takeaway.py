"""Predictions a user takes away: one depth (or disparity) file per image, at the image's own size, named after it.

``kbr eval predict --depth-out DIR`` writes them: the network-size disparity is upsampled to the image's size as the
authors' quickstart does (jspenmar/slowtv_monodepth ``api/quickstart/run.py``: bilinear, ``align_corners=False``, on
disparity), then stored as a 16-bit PNG (``value * 256``, KITTI's convention, 0 = no value), a float32 ``.npy`` or
both. Each file is named after its image's relative path (sub-folders kept), and an existing file is refused unless
``force`` (the house rule: outputs never overwrite a user's file). The predictions NPZ also says where it came from:
``names``, ``ckpt`` and ``ckpt_sha256`` (read by ``load_pred_meta``; the fingerprint is train's,
``kbr.train.models.weights.sha256``, as ``kbr train export`` and ``--init`` record it).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from kbr.eval.predict import IMAGE_SUFFIXES

TAKEAWAY_FORMATS = ("png16", "npy", "both")
TAKEAWAY_WHAT = ("depth", "disparity")
PNG16_SCALE = 256.0  # KITTI's: a 16-bit PNG value v is v / 256 (metres for depth), 0 = no value


def load_pred_meta(path: Path) -> dict:
    """The provenance of a predictions NPZ: ``names`` (list of N str), ``ckpt`` (str) and ``ckpt_sha256`` (str).

    Each is None when the NPZ does not hold it (NPZs written before these fields, or by ``save_preds`` without them).

    Raises:
        ValueError: a field of the wrong kind (one line naming the file).
    """
    path = Path(path)
    out: dict = {"names": None, "ckpt": None, "ckpt_sha256": None}
    with np.load(path, allow_pickle=False) as z:
        n = z["pred"].shape[0] if "pred" in z.files else None
        for key in out:
            if key not in z.files:
                continue
            v = z[key]
            if v.dtype.kind != "U" or (key == "names") != (v.ndim == 1) or (key != "names" and v.ndim != 0):
                want = "an (N,) str array" if key == "names" else "one str"
                raise ValueError(f"{path}: {key!r} must be {want}, got {v.dtype} {v.shape}")
            out[key] = v.tolist() if key == "names" else str(v.item())
    if out["names"] is not None and n is not None and len(out["names"]) != n:
        raise ValueError(f"{path}: {len(out['names'])} names for {n} predictions")
    return out


def takeaway_stems(names: Sequence[str], sources: Sequence | None = None) -> list[Path]:
    """The relative output path (no suffix) of each image's depth file: its name with the suffix dropped.

    Relative names (a folder's file names, a targets NPZ's paths relative to its folder) keep their sub-folders, so
    two images with one stem in different folders never collide. When a name is absolute or climbs out (``..``), every
    image is named relative to the deepest folder holding all of ``sources`` (their paths) instead.

    Raises:
        ValueError: two images would write one file (``a.png`` and ``a.jpg`` side by side).
    """
    import os

    rels = [Path(n) for n in names]
    if any(r.is_absolute() or ".." in r.parts for r in rels):
        if sources is None or not all(isinstance(s, (str, Path)) for s in sources):
            raise ValueError("absolute image names need their paths to be named relative to a common folder")
        full = [Path(os.path.abspath(s)) for s in sources]
        common = Path(os.path.commonpath([p.parent for p in full]))
        rels = [p.relative_to(common) for p in full]
    stems = [r.with_suffix("") if r.suffix.lower() in IMAGE_SUFFIXES else r for r in rels]
    seen: dict[Path, str] = {}
    for stem, name in zip(stems, names):
        if stem in seen:
            raise ValueError(f"{name}: it and {seen[stem]} would both write {stem}.*: rename one of them")
        seen[stem] = name
    return stems


def takeaway_paths(folder: Path, stems: Sequence[Path], fmt: str) -> list[list[Path]]:
    """For each image, the files ``write_takeaway`` writes under ``folder``: ``<stem>.png``, ``<stem>.npy`` or both."""
    if fmt not in TAKEAWAY_FORMATS:
        raise ValueError(f"--depth-format {fmt!r}: choose {', '.join(TAKEAWAY_FORMATS)}")
    suffixes = {"png16": [".png"], "npy": [".npy"], "both": [".png", ".npy"]}[fmt]
    return [[Path(folder) / f"{stem}{s}" for s in suffixes] for stem in stems]


def check_free(paths: Iterable[Path], force: bool, option: str = "--depth-out") -> None:
    """Refuse to overwrite a file the user has (the house rule: ``--force`` replaces it).

    Raises:
        ValueError: ``<path>: exists already: choose another <option>, or --force to overwrite it``.
    """
    for p in paths:
        if p.is_dir():
            raise ValueError(f"{p}: is a folder, not a file {option} can write")
        if p.exists() and not force:
            raise ValueError(f"{p}: exists already: choose another {option}, or --force to overwrite it")


def image_size(src) -> tuple[int, int]:
    """(H, W) of an image path (its header only) or an (H, W, 3) array."""
    from PIL import Image

    if isinstance(src, np.ndarray):
        return int(src.shape[0]), int(src.shape[1])
    try:
        with Image.open(src) as im:
            return int(im.size[1]), int(im.size[0])
    except (OSError, ValueError) as e:
        raise ValueError(f"{src}: cannot read image ({e})") from None


def upsample_disparity(disp: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """The network-size disparity (h, w) at the image's size ``hw``, as the authors' quickstart upsamples it.

    jspenmar/slowtv_monodepth ``api/quickstart/run.py`` ``main``: ``F.interpolate(disp, size=ref_shape,
    mode='bilinear', align_corners=False)`` on the (1, 1, h, w) disparity, ``ref_shape`` being the input image's
    (H, W) before its resize; it upsamples disparity, not depth (``api/quickstart/align.py`` inverts afterwards).
    """
    import torch

    # As read in jspenmar/slowtv_monodepth api/quickstart/run.py (main): bilinear, align_corners=False, on disparity.
    x = torch.from_numpy(np.ascontiguousarray(disp, dtype=np.float32))[None, None]
    if tuple(x.shape[-2:]) != tuple(hw):
        x = torch.nn.functional.interpolate(x, size=tuple(int(v) for v in hw), mode="bilinear", align_corners=False)
    return x[0, 0].numpy()


def disparity_to_depth(disp: np.ndarray) -> np.ndarray:
    """``1 / disp`` where the disparity is positive and finite, 0 (no value) elsewhere; up to scale, like ``disp``."""
    ok = np.isfinite(disp) & (disp > 0)
    return np.where(ok, 1.0 / np.where(ok, disp, 1.0), 0.0).astype(np.float32)


def encode_png16(values: np.ndarray, scale: float = PNG16_SCALE) -> np.ndarray:
    """uint16 ``round(values * scale)`` clipped to [1, 65535] where a value is positive and finite, 0 elsewhere.

    Decode with ``png / scale`` (0 = no value). At the default 256 (KITTI's) depth is kept to 1/512 up to 256.
    """
    ok = np.isfinite(values) & (values > 0)
    q = np.clip(np.round(np.where(ok, values, 0.0).astype(np.float64) * scale), 1, 65535)
    return np.where(ok, q, 0).astype(np.uint16)


def write_takeaway(folder: Path, stems: Sequence[Path], images: Sequence, pred, what: str = "depth",
                   fmt: str = "png16", png_scale: float = PNG16_SCALE, force: bool = False) -> list[Path]:
    """Write one depth (or disparity) file per image, at the image's own size, named after its stem.

    Args:
        folder: output root (created); ``stems[i]`` may hold sub-folders (``takeaway_stems``).
        stems: the relative output path of each image, without a suffix.
        images: the image paths or (H, W, 3) arrays (their size is the output's).
        pred: (N, h, w) network-size disparity, or a list of (h_i, w_i) maps (``load_preds``).
        what: ``depth`` (``1 / disparity``, 0 where none) or ``disparity``; both up to scale (monocular).
        fmt: ``png16`` (uint16 ``value * png_scale``, ``encode_png16``), ``npy`` (float32 (H, W)) or ``both``.
        png_scale: the 16-bit PNG's scale.
        force: overwrite existing files; otherwise an existing file is refused before anything is written.

    Returns:
        The written paths.
    """
    from PIL import Image

    if what not in TAKEAWAY_WHAT:
        raise ValueError(f"--what {what!r}: choose {' or '.join(TAKEAWAY_WHAT)}")
    if not png_scale > 0:
        raise ValueError(f"--png-scale {png_scale}: must be positive")
    paths = takeaway_paths(folder, stems, fmt)
    check_free([p for ps in paths for p in ps], force)
    written = []
    for src, disp, files in zip(images, pred, paths):
        up = upsample_disparity(disp, image_size(src))
        value = disparity_to_depth(up) if what == "depth" else np.where(np.isfinite(up), up, 0).astype(np.float32)
        for p in files:
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_name(f".tmp-{p.name}")
            if p.suffix == ".npy":
                with open(tmp, "wb") as f:
                    np.save(f, value)
            else:
                Image.fromarray(encode_png16(value, png_scale)).save(tmp, format="PNG")
            tmp.replace(p)
            written.append(p)
    return written
