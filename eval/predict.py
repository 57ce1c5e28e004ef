"""Prediction export: load a model through a small loader registry, run it on images, write ``pred``.

A model, whatever its origin, is wrapped as a callable ``(B, 3, H, W) float32 in [0, 1] -> (B, H', W')``
scaled disparity. Loaders are tried in registration order; the first whose ``detect(path)`` is true loads it.
TorchScript is registered at import. Two loaders from ``train`` are registered on the first :func:`load_model`,
tried before TorchScript: ``kbr`` (``train.export``: the ``train`` package's ``last.pt``/``best.pt``) and
``lightning`` (``train.checkpoints``: the PyTorch Lightning checkpoint the KBR authors published, ``kbr.ckpt``,
whose depth net is mapped onto ours). ``eval`` depends on ``train``, never the other way round; an eval-only
install without ``train`` skips them. Checkpoints are unpickled with ``torch.load(weights_only=True)``.

Resizing: for a benchmark (a targets NPZ) images are resized as the authors' evaluation datasets do (PIL
bilinear on the 8-bit image, e.g. slowtv_monodepth ``src/datasets/kitti_raw.py`` ``_load_image``); for a folder
of images as their ``api/quickstart/run.py`` does (torch bilinear, ``align_corners=False``, on the float
image), at the size its ``get_img_shape`` gives (``quickstart_size``).

torch is imported inside the functions, so ``import eval.predict`` stays cheap.
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class Loader:
    """A registered checkpoint loader.

    Attributes:
        name: shown in errors and ``--help``.
        detect: ``detect(path) -> bool``, cheap (no model construction).
        load: ``load(path, device) -> model``.
    """

    name: str
    detect: Callable[[Path], bool]
    load: Callable[[Path, str], Callable]


LOADERS: list[Loader] = []


def register_loader(name: str, detect: Callable[[Path], bool], load: Callable[[Path, str], Callable],
                    first: bool = True) -> None:
    """Register a checkpoint loader.

    Args:
        name: shown in errors and ``--help``.
        detect: ``detect(path) -> bool``, cheap (no model construction).
        load: ``load(path, device) -> model``, the model mapping (B, 3, H, W) in [0, 1] to disparity
            (B, 1, H', W') or (B, H', W').
        first: try this loader before the ones already registered.
    """
    loaders = [x for x in LOADERS if x.name != name]
    entry = Loader(name, detect, load)
    LOADERS[:] = [entry, *loaders] if first else [*loaders, entry]


def is_torchscript(path: Path) -> bool:
    """True for a TorchScript archive (``torch.jit.save``): a zip holding ``<name>/code/``."""
    try:
        with zipfile.ZipFile(path) as z:
            return any("/code/" in n for n in z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def load_torchscript(path: Path, device: str = "cpu") -> Callable:
    """Load a TorchScript depth model in eval mode."""
    import warnings

    import torch

    with warnings.catch_warnings():  # torch >= 2.9 flags TorchScript as deprecated; it still loads fine
        warnings.simplefilter("ignore", FutureWarning)
        model = torch.jit.load(str(path), map_location=device)
    model.eval()
    return model


register_loader("torchscript", is_torchscript, load_torchscript, first=False)


def _register_train_loader() -> None:
    """Register ``kbr train`` checkpoints as ``kbr`` and the authors' Lightning checkpoint as ``lightning``.

    Both go before TorchScript. A no-op when they are registered already, or when the ``train`` package is not
    installed.
    """
    if any(loader.name == "kbr" for loader in LOADERS):
        return
    try:
        from train.checkpoints import is_lightning_checkpoint
        from train.export import is_kbr_checkpoint, load_depth_net, load_lightning_depth_net
    except ImportError:  # an eval-only install: TorchScript models still load
        return
    register_loader("lightning", is_lightning_checkpoint, load_lightning_depth_net, first=True)
    register_loader("kbr", is_kbr_checkpoint, load_depth_net, first=True)


def load_model(path: Path, device: str = "cpu") -> Callable:
    """Load a model with the first registered loader that recognises ``path``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: no loader recognises it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    _register_train_loader()
    for loader in LOADERS:
        if loader.detect(path):
            return loader.load(path, device)
    raise ValueError(f"{path}: not a checkpoint any loader knows ({', '.join(x.name for x in LOADERS)})")


def list_images(folder: Path) -> list[Path]:
    """Images directly inside ``folder``, sorted by name."""
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise ValueError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def read_image(src) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a path or an array."""
    from PIL import Image

    if isinstance(src, np.ndarray):
        img = src
    else:
        try:
            with Image.open(src) as im:
                img = np.asarray(im.convert("RGB"))
        except (OSError, ValueError) as e:
            raise ValueError(f"{src}: cannot read image ({e})") from None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W, 3), got {img.shape}")
    return np.ascontiguousarray(img[..., :3].astype(np.uint8))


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


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of an (H, W, 3) uint8 image to (h, w)."""
    from PIL import Image

    if img.shape[:2] == tuple(size):
        return img
    return np.asarray(Image.fromarray(img).resize((size[1], size[0]), Image.Resampling.BILINEAR))


def _batch(images: Sequence, size: tuple[int, int], resample: str, device: str):
    import torch

    if resample == "pil":
        batch = [resize_image(read_image(x), size) for x in images]
        return torch.from_numpy(np.stack(batch)).to(device).permute(0, 3, 1, 2).float().div_(255)
    if resample != "torch":
        raise ValueError(f"resample must be 'pil' or 'torch', got {resample!r}")
    out = []
    for x in images:  # images may differ in size: each is resized on its own, as the quickstart does
        img = torch.from_numpy(read_image(x)).to(device).permute(2, 0, 1)[None].float().div_(255)
        if tuple(img.shape[-2:]) != tuple(size):
            img = torch.nn.functional.interpolate(img, size=tuple(size), mode="bilinear", align_corners=False)
        out.append(img)
    return torch.cat(out)


def predict(model: Callable, images: Sequence, size: tuple[int, int], batch_size: int = 8, device: str = "cpu",
            progress: Callable[[int], None] | None = None, resample: str = "pil") -> np.ndarray:
    """Run ``model`` on images resized to ``size``.

    Args:
        model: maps (B, 3, h, w) float32 in [0, 1] to (B, 1, h', w') or (B, h', w') disparity.
        images: paths or (H, W, 3) uint8 arrays.
        size: network input (h, w).
        batch_size: images per forward pass.
        device: torch device.
        progress: optional ``progress(n_done)``.
        resample: ``pil`` (bilinear on the 8-bit image, as the authors' evaluation datasets) or ``torch``
            (``F.interpolate`` bilinear on the float image, as their ``api/quickstart/run.py``).

    Returns:
        (N, h', w') float32 scaled disparity.
    """
    import torch

    out = []
    with torch.inference_mode():
        for start in range(0, len(images), batch_size):
            x = _batch(images[start:start + batch_size], size, resample, device)
            batch = x
            y = model(x)
            if isinstance(y, (tuple, list)):
                y = y[0]
            if isinstance(y, dict):
                y = y["disp"]
            if y.ndim == 4:
                if y.shape[1] != 1:
                    raise ValueError(f"model returned {tuple(y.shape)}: expected (B, 1, H, W) or (B, H, W)")
                y = y[:, 0]
            if y.ndim != 3 or y.shape[0] != len(batch):
                raise ValueError(f"model returned {tuple(y.shape)} for a batch of {len(batch)}")
            out.append(y.float().cpu().numpy())
            if progress is not None:
                progress(start + len(batch))
    return np.concatenate(out).astype(np.float32)


def save_preds(path: Path, pred: np.ndarray, **extra) -> Path:
    """Write a predictions NPZ (``pred`` (N, H, W) float32, plus optional metadata) atomically."""
    path = Path(path)
    pred = np.asarray(pred, dtype=np.float32)
    if pred.ndim != 3:
        raise ValueError(f"pred must be (N, H, W), got {pred.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, pred=pred, **{k: np.asarray(v) for k, v in extra.items()})
    tmp.replace(path)
    return path


def load_preds(path: Path) -> np.ndarray:
    """Read ``pred`` from a predictions NPZ."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such predictions file")
    from eval.targets import read_npz_array

    pred = read_npz_array(path, "pred", "predictions NPZ").astype(np.float32)
    if pred.ndim != 3:
        raise ValueError(f"{path}: pred must be (N, H, W), got {pred.shape}")
    return pred


def write_viz(folder: Path, images: Iterable, pred: np.ndarray, names: Sequence[str] | None = None,
              cmap: str = "turbo") -> list[Path]:
    """Write ``<name>.png``: the input beside its colourised prediction (near = warm), one per image.

    Args:
        folder: output folder (created).
        images: paths or (H, W, 3) uint8 arrays, in the order of ``pred``.
        pred: (N, h, w) disparity.
        names: output stems (default ``00000``, ``00001``, ...).
        cmap: a matplotlib colour map.

    Returns:
        The written paths.
    """
    from PIL import Image

    from eval.viz import colourise

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for i, src in enumerate(images):
        img = read_image(src)
        col = colourise(pred[i], cmap=cmap)
        col = np.asarray(Image.fromarray(col).resize((img.shape[1], img.shape[0]), Image.Resampling.BILINEAR))
        name = names[i] if names is not None else f"{i:05d}"
        path = folder / f"{name}.png"
        Image.fromarray(np.concatenate([img, col], axis=1)).save(path)
        written.append(path)
    return written
