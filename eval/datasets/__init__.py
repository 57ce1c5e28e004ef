"""Converters from each benchmark's official on-disk layout to a targets NPZ (see ``eval.targets``).

Each converter is ``convert(src, out, split=None, limit=None, **options) -> int`` (items written) and raises
``MissingDataset`` (a ``FileNotFoundError``) naming what it looked for when the layout is not there; nothing
is checked at import time. Every converter takes ``protocol`` (``kbr`` or ``corrected``, see ``eval.protocol``),
follows it where the authors' export differs (KITTI, NYUD-v2, Mannequin Challenge, DDAD) and records it in the
targets NPZ.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

# name -> module defining ``convert``, or ``module:function`` (imported on use)
CONVERTERS = {
    "kitti_eigen_benchmark": "kbr.eval.datasets.kitti",
    "kitti_eigen": "kbr.eval.datasets.kitti_eigen",  # raw velodyne, 697 frames
    "kitti_eigen_zhou": "kbr.eval.datasets.kitti:convert_zhou",  # the benchmark's improved depth, 700 frames
    "syns_val": "kbr.eval.datasets.syns",
    "syns_test": "kbr.eval.datasets.syns",
    "syns_patches": "kbr.eval.datasets.syns",  # --opt mode=val|test; the dataset it writes is syns_<mode>
    "ddad": "kbr.eval.datasets.ddad",
    "diode_indoors": "kbr.eval.datasets.diode",
    "diode_outdoor": "kbr.eval.datasets.diode",
    "sintel": "kbr.eval.datasets.sintel",
    "nyud": "kbr.eval.datasets.nyud",
    "tum": "kbr.eval.datasets.tum",
    "mannequin": "kbr.eval.datasets.mannequin",
    "rgbd": "kbr.eval.datasets.rgbd",  # your own images beside depth maps (docs/evaluation.md)
}


class MissingDataset(FileNotFoundError):
    """The dataset's official layout was not found under the given source."""


def require(path: Path, what: str) -> Path:
    """Return ``path`` if it exists, else raise ``MissingDataset`` naming ``what`` and the path."""
    if not Path(path).exists():
        raise MissingDataset(f"{what} not found: {path}")
    return Path(path)


def convert(name: str, src: Path, out: Path, protocol: str = "kbr", **options) -> int:
    """Convert dataset ``name`` from ``src`` into the targets NPZ ``out``.

    Args:
        name: a key of ``CONVERTERS``.
        src: the dataset's root in its official layout.
        out: the targets NPZ to write.
        protocol: ``kbr`` (the authors' export, quirks included) or ``corrected`` (see ``eval.protocol``).
        **options: converter options (``split``, ``limit``, ...).

    Returns:
        The number of items written.

    Raises:
        ValueError: unknown dataset name or protocol.
        MissingDataset: the official layout is not under ``src``.
    """
    from kbr.eval.protocol import check_protocol

    if name not in CONVERTERS:
        raise ValueError(f"unknown dataset {name!r}: choose one of {', '.join(CONVERTERS)}")
    check_protocol(protocol)
    module_name, _, function = CONVERTERS[name].partition(":")
    module = importlib.import_module(module_name)
    src = require(Path(src), f"{name} source")
    if name.startswith("diode_"):
        options.setdefault("scene", name.removeprefix("diode_"))
    if name in ("syns_val", "syns_test"):
        options.setdefault("mode", name.removeprefix("syns_"))
    return getattr(module, function or "convert")(src, Path(out), protocol=protocol, **options)


def read_png_depth(path: Path, scale: float) -> np.ndarray:
    """A 16-bit PNG depth map divided by ``scale`` (KITTI: 256, TUM: 5000); 0 stays invalid.

    Raises:
        ValueError: the file is not a readable image, has colour channels, or is not an integer one (one line naming
            the file).
    """
    from PIL import Image

    try:
        with Image.open(path) as im:
            raw = np.asarray(im)
    except (OSError, ValueError) as e:  # PIL's UnidentifiedImageError is an OSError
        raise ValueError(f"{path}: not a readable depth PNG ({_first_line(e)})") from None
    if raw.ndim != 2:
        raise ValueError(f"{path}: a {raw.shape[2] if raw.ndim == 3 else raw.ndim}-channel (colour) PNG, not a depth "
                         "map: expected one 16-bit channel")
    if raw.dtype not in (np.uint16, np.int32, np.uint8, np.int16):
        raise ValueError(f"{path}: expected an integer depth PNG, got {raw.dtype}")
    return raw.astype(np.float32) / scale


def read_json(path: Path):
    """A JSON file's content.

    Raises:
        ValueError: the file is not valid JSON (one line naming the file and the position).
    """
    import json

    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({_first_line(e)})") from None


def read_npy(path: Path, key: str | None = None) -> np.ndarray:
    """An array from a ``.npy`` file, or array ``key`` of a ``.npz`` file (pickles are refused).

    Raises:
        ValueError: the file is not a readable NumPy file (text, a pickle, a truncated file), or lacks ``key`` (one
            line naming the file).
    """
    import zipfile

    try:
        with open(path, "rb") as f:
            head = f.read(6)
    except OSError as e:
        raise ValueError(f"{path}: not a readable NumPy file ({_first_line(e)})") from None
    if not head.startswith((b"\x93NUMPY", b"PK")):
        what = "a pickle, refused (it could run code when opened)" if head[:1] == b"\x80" else (
            "empty" if not head else "no .npy or .npz header: text or another format")
        raise ValueError(f"{path}: not a NumPy file ({what})")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            return data
        with data:
            if key is None or key not in data.files:
                raise ValueError(f"no array {key!r} (has {sorted(data.files)})")
            return np.asarray(data[key])
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: not a readable NumPy file ({_first_line(e)})") from None


def require_depth(depth: np.ndarray, path: Path, why: str = "every value is NaN, inf, zero or negative") -> np.ndarray:
    """``depth`` if it holds a valid (finite, positive) value, else a ``ValueError`` naming ``path`` and ``why``."""
    if not (np.isfinite(depth) & (depth > 0)).any():
        raise ValueError(f"{path}: no valid depth ({why})")
    return depth


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def read_lines(path: Path) -> list[list[str]]:
    """Whitespace-split non-empty, non-comment lines of a text file."""
    out = []
    for line in Path(path).read_text(encoding="latin-1").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            out.append(line.split())
    return out


def apply_limit(items: list, limit: int | None) -> list:
    """The first ``limit`` items (all when ``limit`` is None or 0)."""
    return items[:limit] if limit else items
