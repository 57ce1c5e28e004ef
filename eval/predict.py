"""Prediction export: load a model through a small loader registry, run it on images, write ``pred``.

A model, whatever its origin, is wrapped as a callable ``(B, 3, H, W) float32 in [0, 1] -> (B, H', W')``
scaled disparity. Loaders are tried in registration order; the first whose ``detect(path)`` is true loads it.
TorchScript and ONNX (on onnxruntime, where it is installed) are registered at import; a model that ``kbr train
export`` wrote carries its input size (``eval.sizes.export_record``), at which every image is fed. Two loaders
from ``train`` are registered on the first :func:`load_model`, tried before TorchScript: ``kbr`` (``train.export``:
the ``train`` package's ``last.pt``/``best.pt``) and ``lightning`` (``train.checkpoints``: the PyTorch Lightning
checkpoint the KBR authors published, ``kbr.ckpt``, whose depth net is mapped onto ours). ``eval`` depends on
``train``, never the other way round; an eval-only install without ``train`` skips them. Checkpoints are
unpickled with ``torch.load(weights_only=True)``.

Resizing: for a benchmark (a targets NPZ) images are resized as the authors' evaluation datasets do (PIL
bilinear on the 8-bit image, e.g. slowtv_monodepth ``src/datasets/kitti_raw.py`` ``_load_image``); for a folder
of images as their ``api/quickstart/run.py`` does (torch bilinear, ``align_corners=False``, on the float
image), each image at the size its ``get_img_shape`` gives it (``eval.sizes``), so a folder of mixed sizes and
orientations gives predictions of mixed sizes: the NPZ then holds them zero-padded with their true sizes in
``shape`` (``save_preds``, ``load_preds``).

What a user takes away: ``kbr eval predict`` also stores ``names``, ``ckpt`` and ``ckpt_sha256`` in the NPZ
(``load_pred_meta``); ``--depth-out`` writes each image's depth or disparity at the image's own size
(``eval.takeaway``).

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


class ModelLoadError(ValueError):
    """A model file that no loader recognises, or that its loader cannot read (a corrupt or truncated file)."""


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

def is_onnx(path: Path) -> bool:
    """True for an ``.onnx`` file (ONNX has no magic number: its suffix says it)."""
    return Path(path).suffix.lower() == ".onnx"


class OnnxModel:
    """An ONNX depth model on onnxruntime, called like a torch module: (B, 3, H, W) tensor -> its output tensor."""

    def __init__(self, path: Path, device: str = "cpu"):
        try:
            import onnxruntime as ort
        except ImportError:
            raise ValueError(f"{path}: an ONNX model needs onnxruntime (pip install onnxruntime)") from None
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if str(device).startswith("cuda") else [
            "CPUExecutionProvider"]
        available = set(ort.get_available_providers())
        self.session = ort.InferenceSession(str(path), providers=[p for p in providers if p in available])
        self.input = self.session.get_inputs()[0].name

    def __call__(self, x):
        """Run the model on a batch ``x`` (a torch tensor); the output is a torch tensor on ``x``'s device."""
        import torch

        y = self.session.run(None, {self.input: x.detach().float().cpu().numpy()})[0]
        return torch.from_numpy(y).to(x.device)


register_loader("onnx", is_onnx, OnnxModel, first=False)


def _register_train_loader() -> None:
    """Register ``kbr train`` checkpoints as ``kbr`` and the authors' Lightning checkpoint as ``lightning``.

    Both go before TorchScript. A no-op when they are registered already, or when the ``train`` package is not
    installed.
    """
    if any(loader.name == "kbr" for loader in LOADERS):
        return
    try:
        from kbr.train.checkpoints import is_lightning_checkpoint
        from kbr.train.export import is_kbr_checkpoint, load_depth_net, load_lightning_depth_net
    except ImportError:  # an eval-only install: TorchScript models still load
        return
    register_loader("lightning", is_lightning_checkpoint, load_lightning_depth_net, first=True)
    register_loader("kbr", is_kbr_checkpoint, load_depth_net, first=True)


def load_model(path: Path, device: str = "cpu") -> Callable:
    """Load a model with the first registered loader that recognises ``path``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ModelLoadError: no loader recognises it, or the one that does cannot read it (one line naming the file).
    """
    import pickle

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    _register_train_loader()
    for loader in LOADERS:
        if loader.detect(path):
            try:
                return loader.load(path, device)
            except ModelLoadError:
                raise
            except ValueError as e:  # the loaders' own one-line errors
                raise ModelLoadError(str(e)) from None
            except (RuntimeError, OSError, EOFError, KeyError, pickle.UnpicklingError, zipfile.BadZipFile) as e:
                raise ModelLoadError(f"{path}: a corrupt {loader.name} model ({_first_line(e)})") from None
    raise ModelLoadError(f"{path}: not a checkpoint any loader knows ({', '.join(x.name for x in LOADERS)})")


def _first_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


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


def predict(model: Callable, images: Sequence, size, batch_size: int = 8, device: str = "cpu",
            progress: Callable[[int], None] | None = None, resample: str = "pil") -> np.ndarray | list[np.ndarray]:
    """Run ``model`` on images resized to ``size``.

    Args:
        model: maps (B, 3, h, w) float32 in [0, 1] to (B, 1, h', w') or (B, h', w') disparity.
        images: paths or (H, W, 3) uint8 arrays.
        size: network input (h, w) for every image, or a list of one (h, w) per image (images of one size are
            batched together; the output keeps the input order).
        batch_size: images per forward pass.
        device: torch device.
        progress: optional ``progress(n_done)``.
        resample: ``pil`` (bilinear on the 8-bit image, as the authors' evaluation datasets) or ``torch``
            (``F.interpolate`` bilinear on the float image, as their ``api/quickstart/run.py``).

    Returns:
        (N, h', w') float32 scaled disparity; a list of N (h_i', w_i') arrays when the sizes differ.
    """
    import torch

    sizes = [tuple(int(x) for x in s) for s in size] if size and not np.isscalar(size[0]) else [tuple(size)] * len(
        images)
    if len(sizes) != len(images):
        raise ValueError(f"{len(sizes)} sizes for {len(images)} images")
    groups: dict[tuple[int, int], list[int]] = {}
    for i, hw in enumerate(sizes):
        groups.setdefault(hw, []).append(i)
    out: list[np.ndarray | None] = [None] * len(images)
    done = 0
    with torch.inference_mode():
        for hw, idx in groups.items():
            for start in range(0, len(idx), batch_size):
                chunk = idx[start:start + batch_size]
                y = _forward(model, _batch([images[i] for i in chunk], hw, resample, device))
                for i, yi in zip(chunk, y):
                    out[i] = yi
                done += len(chunk)
                if progress is not None:
                    progress(done)
    if len({o.shape for o in out}) == 1:
        return np.stack(out).astype(np.float32)
    return [o.astype(np.float32) for o in out]


def _forward(model: Callable, x) -> np.ndarray:
    """The model's (B, h', w') float32 disparity for a batch ``x`` (B, 3, h, w)."""
    y = model(x)
    if isinstance(y, (tuple, list)):
        y = y[0]
    if isinstance(y, dict):
        y = y["disp"]
    if y.ndim == 4:
        if y.shape[1] != 1:
            raise ValueError(f"model returned {tuple(y.shape)}: expected (B, 1, H, W) or (B, H, W)")
        y = y[:, 0]
    if y.ndim != 3 or y.shape[0] != len(x):
        raise ValueError(f"model returned {tuple(y.shape)} for a batch of {len(x)}")
    return y.float().cpu().numpy()


def save_preds(path: Path, pred, **extra) -> Path:
    """Write a predictions NPZ atomically: ``pred`` float32 plus optional metadata arrays.

    Args:
        path: the ``.npz`` to write.
        pred: (N, H, W) scaled disparity, or a list of N (H_i, W_i) maps of different sizes: then ``pred`` holds them
            zero-padded at the bottom/right to (N, H_max, W_max) and ``shape`` (N, 2) int holds each true size (the
            convention of the targets NPZ; ``load_preds`` gives the maps back unpadded).
        **extra: further arrays stored beside ``pred`` (e.g. ``size``).

    Returns:
        ``path``.
    """
    from kbr.eval.targets import stack_padded

    path = Path(path)
    if isinstance(pred, (list, tuple)):
        maps = [np.asarray(p, dtype=np.float32) for p in pred]
        if any(m.ndim != 2 for m in maps):
            raise ValueError(f"pred maps must be (H, W), got {[m.shape for m in maps if m.ndim != 2][0]}")
        pred, sizes = stack_padded(maps)
        if len({tuple(x) for x in sizes}) > 1:
            extra["shape"] = sizes
    pred = np.asarray(pred, dtype=np.float32)
    if pred.ndim != 3:
        raise ValueError(f"pred must be (N, H, W), got {pred.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, pred=pred, **{k: np.asarray(v) for k, v in extra.items()})
    tmp.replace(path)
    return path


def load_preds(path: Path) -> np.ndarray | list[np.ndarray]:
    """Read ``pred`` from a predictions NPZ: (N, H, W), or a list of N (H_i, W_i) maps when it holds ``shape``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a predictions NPZ (one line naming the file and what is wrong).
    """
    from kbr.eval.targets import read_npz_array

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such predictions file")
    pred = read_npz_array(path, "pred", "predictions NPZ").astype(np.float32)
    if pred.ndim != 3:
        raise ValueError(f"{path}: pred must be (N, H, W), got {pred.shape}")
    with np.load(path, allow_pickle=False) as z:
        shape = z["shape"] if "shape" in z.files else None
    if shape is None:
        return pred
    if shape.shape != (len(pred), 2) or (shape > np.array(pred.shape[1:])).any() or (shape < 1).any():
        raise ValueError(f"{path}: shape must be ({len(pred)}, 2) sizes within {pred.shape[1:]}, got {shape.tolist()}")
    return [p[:h, :w] for p, (h, w) in zip(pred, shape.tolist())]


def write_viz(folder: Path, images: Iterable, pred, names: Sequence[str] | None = None,
              cmap: str = "turbo", vmin: float | None = None, vmax: float | None = None) -> list[Path]:
    """Write ``<name>.png``: the input, its colourised prediction (near = warm) and a labelled colour bar.

    Args:
        folder: output folder (created).
        images: paths or (H, W, 3) uint8 arrays, in the order of ``pred``.
        pred: (N, h, w) disparity, or a list of (h_i, w_i) maps.
        names: output stems (default ``00000``, ``00001``, ...).
        cmap: a matplotlib colour map.
        vmin: the disparity at the bottom of the colour map for every image (default: each image's 5th percentile;
            ``eval.viz``).
        vmax: the disparity at the top (default: each image's 95th percentile).

    Returns:
        The written paths.
    """
    from PIL import Image

    from kbr.eval.viz import colour_bar, colourise, disparity_range

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for i, src in enumerate(images):
        img = read_image(src)
        lo, hi = disparity_range(pred[i], vmin, vmax)
        col = colourise(pred[i], cmap=cmap, vmin=lo, vmax=hi)
        col = np.asarray(Image.fromarray(col).resize((img.shape[1], img.shape[0]), Image.Resampling.BILINEAR))
        name = names[i] if names is not None else f"{i:05d}"
        path = folder / f"{name}.png"
        Image.fromarray(np.concatenate([img, col, colour_bar(img.shape[0], lo, hi, cmap)], axis=1)).save(path)
        written.append(path)
    return written
