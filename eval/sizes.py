"""Network input sizes: the authors' quickstart rule, the benchmarks' sizes, a checkpoint's own, an export's one.

An exported model (``kbr train export``) was traced at one input size, which its record holds (``export_record``).

``default_sizes`` is what ``kbr eval predict`` uses when ``--size`` is not given (see ``eval.runner.run_predict``):
one size per image, so a folder of mixed sizes and orientations is predicted image by image at its own size.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

EXPORT_RECORD = "kbr.json"  # what `kbr train export` records inside the file (kbr.train.export_model.RECORD)


def quickstart_size(h: int, w: int, width: int = 640, height: int = 384) -> tuple[int, int]:
    """Network input size for an (h, w) image by the rule of the authors' ``api/quickstart/run.py``.

    ``get_img_shape``: a landscape (or square) image gets ``width`` columns and ``int(width * h / w)`` rows, a
    portrait one ``height`` rows and ``int(height * w / h)`` columns; each side is then rounded to the nearest
    multiple of 32 (Python's ``round``: halves to even).

    Args:
        h: image height.
        w: image width.
        width: the width of landscape images.
        height: the height of portrait images.

    Returns:
        (rows, columns).
    """
    new_h, new_w = (int(width * h / w), width) if w >= h else (height, int(height * w / h))
    return max(32, round(new_h / 32) * 32), max(32, round(new_w / 32) * 32)


def image_hw(src) -> tuple[int, int]:
    """(H, W) of an image path (its header only) or array."""
    from PIL import Image

    if isinstance(src, np.ndarray):
        return int(src.shape[0]), int(src.shape[1])
    try:
        with Image.open(src) as im:
            return im.height, im.width
    except (OSError, ValueError) as e:
        raise ValueError(f"{src}: cannot read image ({e})") from None


def trained_size(path: Path) -> tuple[int, int] | None:
    """The network size (h, w) a ``kbr train`` checkpoint was trained at (its config's ``data.size``), else None."""
    try:
        from kbr.train.checkpoints import load_checkpoint
        from kbr.train.export import is_kbr_checkpoint
    except ImportError:
        return None
    if not is_kbr_checkpoint(path):
        return None
    cfg = load_checkpoint(path).get("config") or {}
    size = (cfg.get("data") or {}).get("size") if isinstance(cfg, dict) else None
    return (int(size[0]), int(size[1])) if size and len(size) == 2 else None


def export_record(path: Path) -> dict | None:
    """The record ``kbr train export`` wrote with a model (input size, mean and std, depth range, source), or None.

    Read from inside the file (a TorchScript archive's extra file ``kbr.json``), else from beside it
    (``<path>.json``), else from an ONNX model's metadata (with onnxruntime installed).
    """
    import json

    from kbr.eval.predict import is_onnx

    path = Path(path)
    text = None
    try:
        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if n.endswith(f"/extra/{EXPORT_RECORD}")]
            text = z.read(names[0]).decode() if names else None
    except (zipfile.BadZipFile, OSError):
        pass
    side = Path(f"{path}.json")
    if text is None and side.is_file():
        text = side.read_text()
    if text is None and is_onnx(path):
        try:
            import onnxruntime as ort

            text = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_modelmeta() \
                .custom_metadata_map.get(EXPORT_RECORD)
        except Exception:  # no onnxruntime, or not a model it reads: no record
            text = None
    try:
        rec = json.loads(text) if text else None
    except ValueError:
        return None
    return rec if isinstance(rec, dict) and "input_size" in rec else None


def default_sizes(sources: Sequence, spec_size: tuple[int, int] | None = None,
                  trained: tuple[int, int] | None = None, folder: bool = True) -> list[tuple[int, int]]:
    """The network input (h, w) of each image when ``--size`` is not given.

    Args:
        sources: the image paths or arrays.
        spec_size: the benchmark's KBR size (``eval.targets.DatasetSpec.size``), used for every image.
        trained: the size a ``kbr train`` checkpoint was trained at (``trained_size``): the benchmark's size is
            rescaled to its width (a model trained at 64x96 predicts NYUD-v2 at 64x96, not 480x640), and a folder's
            rule uses its width and height in place of 640 and 384. The KBR models (trained 640 wide) are unchanged.
        folder: a folder of images (the quickstart rule, ``quickstart_size``, per image) rather than a targets NPZ
            of an unknown dataset (640 wide keeping each image's aspect, ``eval.targets.default_size``).

    Returns:
        One (h, w) per source.
    """
    from kbr.eval.targets import default_size

    if spec_size is not None:
        hw = default_size(*spec_size, width=trained[1]) if trained and trained[1] != spec_size[1] else spec_size
        return [tuple(hw)] * len(sources)
    if folder:
        kw = {"width": trained[1], "height": trained[0]} if trained else {}
        return [quickstart_size(*image_hw(x), **kw) for x in sources]
    return [default_size(*image_hw(x), width=trained[1] if trained else 640) for x in sources]
