"""Your own RGB-D frames: a folder of images beside a folder of depth maps, matched by name.

Layout (docs/evaluation.md, "Your own images with depth")::

    SRC/rgb/0001.jpg            # or image/, images/; .jpg .jpeg .png .bmp .tif .tiff .webp; sub-folders allowed
    SRC/depth/0001.npy          # same relative path and stem: .npy (float, metres), .png (16-bit, / depth_scale),
                                # .exr (float, metres; needs the OpenEXR package)
    SRC/mask/0001.png           # optional: nonzero = valid (.png or .npy), the depth map's size
    SRC/intrinsics.txt          # optional, one camera for every image below it: "fx fy cx cy" or the 3x3 K
    SRC/rgb/seq_a/intrinsics.txt    # optional, for the images of that folder (the nearest file wins)
    SRC/intrinsics/0001.txt     # optional, per image (before any folder file); .json: {"fx", "fy", "cx", "cy"} or {"K"}

Depth in metres is the stored value divided by ``depth_scale`` (required for PNGs: 1000 for millimetres, 5000 for
TUM, 256 for KITTI; 1 by default for ``.npy``/``.exr``). Pixels outside (``min_depth``, ``max_depth``), not finite,
or masked out are invalid (0). Intrinsics are in pixels of the image; a depth map of another size gets them
rescaled. With intrinsics for every image the point-cloud metrics are on (``cloud``); without any, K is a nominal
camera (focal length = the larger side) and scoring reports delta < 1.25 instead. The split is recorded under the
name ``dataset`` (``rgbd`` by default): its column in ``kbr eval table``. Any bad item stops the conversion with one
line naming its file.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, read_json, read_npy
from kbr.eval.geometry import intrinsics, resize_K
from kbr.eval.targets import save_targets

IMAGE_DIRS = ("rgb", "image", "images")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
DEPTH_SUFFIXES = (".npy", ".png", ".exr")
K_SUFFIXES = (".txt", ".json")


def _number(value, option: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"--opt {option}={value!r}: expected a number") from None
    if not math.isfinite(x) or x < 0:
        raise ValueError(f"--opt {option}={value!r}: expected a finite number >= 0")
    return x


def _by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[Path, Path]:
    """Files of ``folder`` (recursively) with one of ``suffixes``, keyed by relative path without suffix."""
    out: dict[Path, Path] = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.suffix.lower() in suffixes:
            key = p.relative_to(folder).with_suffix("")
            if key in out:
                raise ValueError(f"{p}: two files for {key} ({out[key].name} and {p.name})")
            out[key] = p
    return out


def read_exr(path: Path) -> np.ndarray:
    """(H, W) float32 of a one-channel EXR (or its ``Z``/``Y``/``R`` channel), with the OpenEXR package."""
    try:
        import OpenEXR
    except ImportError:
        raise ValueError(f"{path}: reading .exr needs the OpenEXR package (pip install OpenEXR), or save the depth "
                         "as .npy") from None
    try:
        with OpenEXR.File(str(path)) as f:
            channels = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError for anything it cannot read
        raise ValueError(f"{path}: not a readable EXR ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
                         ) from None
    name = next((c for c in ("Z", "Y", "depth", "R") if c in channels), None)
    if name is None and len(channels) == 1:
        name = next(iter(channels))
    if name is None:
        raise ValueError(f"{path}: which channel is depth? it has {sorted(channels)} (expected Z, Y, R or one)")
    x = channels[name]
    return (x[..., 0] if x.ndim == 3 else x).astype(np.float32)


def read_depth(path: Path, scale: float | None) -> np.ndarray:
    """(H, W) float32 metres (not yet range-checked) from a ``.npy``, 16-bit ``.png`` or ``.exr`` depth map.

    Raises:
        ValueError: unreadable, not one channel, or a PNG without ``depth_scale`` (one line naming the file).
    """
    from PIL import Image

    suffix = path.suffix.lower()
    if suffix == ".png":
        if scale is None:
            raise ValueError(f"{path}: a PNG depth map needs --opt depth_scale=N (metres = value / N: 1000 for "
                             "millimetres, 5000 for TUM, 256 for KITTI)")
        try:
            with Image.open(path) as im:
                raw = np.asarray(im)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable PNG ({str(e).splitlines()[0]})") from None
        if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32):
            kind = f"{raw.shape[2]} channels" if raw.ndim == 3 else f"{raw.dtype} values"
            raise ValueError(f"{path}: a depth PNG must be one 16-bit channel, this one has {kind} (a colourised "
                             "depth image cannot be read back as depth)")
        return raw.astype(np.float32) / scale
    depth = read_exr(path) if suffix == ".exr" else read_npy(path)
    if depth.ndim == 3 and 1 in (depth.shape[0], depth.shape[-1]):
        depth = depth.squeeze()
    if depth.ndim != 2 or depth.dtype.kind not in "fiu":
        raise ValueError(f"{path}: a depth map must be (H, W) numbers, got {depth.dtype} {depth.shape}")
    return depth.astype(np.float32) / (scale or 1.0)


def read_mask(path: Path) -> np.ndarray:
    """(H, W) bool from a ``.png`` or ``.npy`` mask (nonzero = valid)."""
    from PIL import Image

    if path.suffix.lower() == ".npy":
        m = read_npy(path)
    else:
        try:
            with Image.open(path) as im:
                m = np.asarray(im.convert("L") if im.mode not in ("L", "1", "I;16", "I") else im)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable mask image ({str(e).splitlines()[0]})") from None
    m = m.squeeze() if m.ndim == 3 and 1 in (m.shape[0], m.shape[-1]) else m
    if m.ndim != 2:
        raise ValueError(f"{path}: a mask must be (H, W), got {m.shape}")
    return m != 0


def read_intrinsics(path: Path) -> np.ndarray:
    """(4, 4) K from ``fx fy cx cy`` or 9 numbers (a 3x3 K, row by row) in a ``.txt``, or a ``.json``.

    Raises:
        ValueError: not 4 or 9 finite numbers, or focal lengths that are not positive (one line naming the file).
    """
    if path.suffix.lower() == ".json":
        data = read_json(path)
        if isinstance(data, dict) and "K" in data:
            vals = data["K"]
        elif isinstance(data, dict) and all(k in data for k in ("fx", "fy", "cx", "cy")):
            vals = [data[k] for k in ("fx", "fy", "cx", "cy")]
        else:
            raise ValueError(f"{path}: expected {{\"fx\", \"fy\", \"cx\", \"cy\"}} or {{\"K\": 3x3}}")
        try:
            vals = np.asarray(vals, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise ValueError(f"{path}: intrinsics must be numbers") from None
    else:
        text = " ".join(line.split("#")[0] for line in path.read_text(encoding="utf-8", errors="replace").splitlines())
        try:
            vals = np.array(text.replace(",", " ").split(), dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path}: intrinsics must be numbers ('fx fy cx cy', or the 3x3 K row by row)") from None
    if vals.size == 9:
        vals = vals.reshape(3, 3)[[0, 1, 0, 1], [0, 1, 2, 2]]
    if vals.size != 4 or not np.isfinite(vals).all() or (vals[:2] <= 0).any():
        raise ValueError(f"{path}: expected 'fx fy cx cy' or a 3x3 K with positive focal lengths, got "
                         f"{vals.size} numbers {vals.ravel()[:9].tolist()}")
    return intrinsics(*vals)


def _find_K(src: Path, image_dir: Path, key: Path) -> Path | None:
    """The per-image intrinsics file of ``key``, else the nearest ``intrinsics.*`` from its folder up to ``src``."""
    for suffix in K_SUFFIXES:
        if (p := src / "intrinsics" / key.with_suffix(suffix)).is_file():
            return p
    folder = image_dir / key.parent
    while True:
        for suffix in K_SUFFIXES:
            if (p := folder / f"intrinsics{suffix}").is_file():
                return p
        if folder == src or src not in folder.parents:
            return None
        folder = folder.parent


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None, protocol: str = "kbr",
            depth_scale=None, min_depth=0.0, max_depth=None, dataset: str = "rgbd") -> int:
    """Convert a folder of images and depth maps into the targets NPZ ``out`` (layout: module docstring).

    Args:
        src: the folder holding ``rgb/`` (or ``image/``, ``images/``) and ``depth/``.
        out: the targets NPZ to write.
        split: optional text file of the items to keep, one relative path (with or without suffix) per line.
        limit: first N items (0 or None for all).
        protocol: recorded in the NPZ (the folder converts the same under both).
        depth_scale: metres = stored value / depth_scale (needed for PNGs).
        min_depth: depths at or below are invalid (m).
        max_depth: depths at or above are invalid (m); None = no limit.
        dataset: the dataset name recorded (the table's column).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: no image or depth folder, or no images.
        ValueError: a bad item (one line naming its file) or option.
    """
    src = Path(src)
    image_dir = next((src / d for d in IMAGE_DIRS if (src / d).is_dir()), None)
    if image_dir is None or not (src / "depth").is_dir():
        raise MissingDataset(f"{src}: expected the folders rgb/ (or image/, images/) and depth/ "
                             "(see docs/evaluation.md)")
    scale = None if depth_scale is None else _number(depth_scale, "depth_scale")
    if scale == 0:
        raise ValueError("--opt depth_scale=0: must be positive")
    lo = _number(min_depth, "min_depth")
    hi = None if max_depth is None else _number(max_depth, "max_depth")
    if hi is not None and hi <= lo:
        raise ValueError(f"--opt max_depth={max_depth}: must exceed min_depth {lo}")
    images, depths = _by_stem(image_dir, IMAGE_SUFFIXES), _by_stem(src / "depth", DEPTH_SUFFIXES)
    masks = _by_stem(src / "mask", (".png", ".npy")) if (src / "mask").is_dir() else {}
    if split:
        keys = [Path(line.strip()).with_suffix("") for line in Path(split).read_text().splitlines() if line.strip()]
        missing = [k for k in keys if k not in images]
        if missing:
            raise ValueError(f"{split}: {missing[0]} is not an image under {image_dir}")
    else:
        keys = list(images)
        orphans = sorted(set(depths) - set(images))
        if orphans:
            raise ValueError(f"{depths[orphans[0]]}: a depth map without an image (expected "
                             f"{image_dir / orphans[0]}.jpg or .png)")
    keys = keys[:limit] if limit else keys
    if not keys:
        raise MissingDataset(f"{image_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    out_depths, Ks, has_K = [], [], []
    for key in keys:
        out_depths.append(_item_depth(images[key], depths.get(key), masks.get(key), scale, lo, hi, src, key))
        K_file = _find_K(src, image_dir, key)
        Ks.append(_item_K(images[key], K_file, out_depths[-1].shape))
        has_K.append(K_file is not None)
    if any(has_K) and not all(has_K):
        first = keys[has_K.index(False)]
        raise ValueError(f"{images[first]}: no intrinsics file, while other images have one (give intrinsics for "
                         "every image, or for none)")
    save_targets(out, out_depths, np.stack(Ks), images=[images[k] for k in keys], dataset=dataset, cloud=all(has_K),
                 protocol=protocol)
    return len(keys)


def _item_depth(image: Path, depth_file: Path | None, mask_file: Path | None, scale: float | None, lo: float,
                hi: float | None, src: Path, key: Path) -> np.ndarray:
    if depth_file is None:
        raise ValueError(f"{image}: no depth map (expected {src / 'depth' / key}.npy, .png or .exr)")
    depth = read_depth(depth_file, scale)
    valid = np.isfinite(depth) & (depth > lo)
    if hi is not None:
        valid &= depth < hi
    if mask_file is not None:
        mask = read_mask(mask_file)
        if mask.shape != depth.shape:
            raise ValueError(f"{mask_file}: mask {mask.shape[1]}x{mask.shape[0]} for a depth map of "
                             f"{depth.shape[1]}x{depth.shape[0]}")
        valid &= mask
    if not valid.any():
        where = f"in ({lo:g}, {hi:g}) m" if hi is not None else f"above {lo:g} m"
        raise ValueError(f"{depth_file}: no valid depth {where}{' inside the mask' if mask_file else ''} (is "
                         f"depth_scale {scale or 1:g} right?)")
    return np.where(valid, depth, 0).astype(np.float32)


def _item_K(image: Path, K_file: Path | None, depth_hw: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(image) as im:
            hw = (im.height, im.width)
    except (OSError, ValueError) as e:
        raise ValueError(f"{image}: not a readable image ({str(e).splitlines()[0]})") from None
    K = read_intrinsics(K_file) if K_file is not None else intrinsics(max(hw), max(hw), hw[1] / 2, hw[0] / 2)
    return K if tuple(depth_hw) == hw else resize_K(K, hw, depth_hw)
