"""NYU Depth v2 (Silberman et al. 2012): the 654 test images of the labelled set (Eigen's split).

Official files::

    SRC/nyu_depth_v2_labeled.mat   # 'images' 480x640x3xN uint8, 'depths' 480x640xN float (m), MATLAB order
    SRC/splits.mat                 # 'trainNdxs', 'testNdxs': 1-based indices into the labelled set

``SRC`` may also be the ``.mat`` file itself (``splits.mat`` then sits beside it). The official file is MATLAB
v7.3 (HDF5, read with h5py: arrays appear transposed, e.g. images (N, 3, 640, 480)); v5 files are read with
scipy.io. The images are not separate files, so they are written as PNGs to ``<out stem>_images/``.
K: the RGB intrinsics of the NYU toolbox (``camera_params.m``); ``cloud`` is False (as KBR).

The image set follows the protocol. ``corrected``: test item i is labelled frame ``testNdxs[i] - 1`` (0-based).
``kbr``: the authors' export decrements the index twice (jspenmar/slowtv_monodepth
``api/data/preprocess/export_nyud.py`` ``export_split``: ``i -= 1``, then ``data['images'][i-1]`` and
``data['depths'][i-1]``), so test item i is frame ``testNdxs[i] - 2``, and ``testNdxs[i] = 1`` wraps around to the
last frame (Python's negative index). Image and depth stay a matching pair either way; the PNGs are named by
the 0-based frame they hold.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, apply_limit, require
from kbr.eval.geometry import intrinsics
from kbr.eval.targets import save_targets

K_RGB = (5.1885790117450188e02, 5.1946961112127485e02, 3.2558244941119034e02, 2.5373616633400465e02)


def _is_hdf5(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(520)
    return b"\x89HDF\r\n\x1a\n" in head


def read_labelled(path: Path, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images (n, 480, 640, 3) uint8, depths (n, 480, 640) float32 and the frames read, for 0-based ``indices``.

    A negative index counts from the end, as in Python (``-1`` is the last frame); the frames returned are the
    non-negative indices actually read.
    """
    indices = np.asarray(indices, dtype=np.int64)
    if _is_hdf5(path):
        try:
            import h5py
        except ImportError:
            raise MissingDataset(f"{path} is MATLAB v7.3 (HDF5): install h5py to read it") from None
        with h5py.File(path, "r") as f:
            frames = _wrap(indices, f["images"].shape[0], path)
            sel = np.unique(frames)  # h5py reads increasing, unique indices
            imgs = f["images"][sel]  # (n, 3, W, H)
            deps = f["depths"][sel]  # (n, W, H)
        pos = np.searchsorted(sel, frames)
        return imgs[pos].transpose(0, 3, 2, 1), deps[pos].transpose(0, 2, 1).astype(np.float32), frames
    from scipy.io import loadmat

    m = loadmat(path, variable_names=["images", "depths"])
    imgs, deps = m["images"], m["depths"]  # (H, W, 3, N), (H, W, N)
    frames = _wrap(indices, imgs.shape[-1], path)
    return (imgs[..., frames].transpose(3, 0, 1, 2), deps[..., frames].transpose(2, 0, 1).astype(np.float32),
            frames)


def _wrap(indices: np.ndarray, n: int, path: Path) -> np.ndarray:
    if len(indices) and (indices.max() >= n or indices.min() < -n):
        raise ValueError(f"{path}: test index out of range for {n} labelled frames")
    return np.where(indices < 0, indices + n, indices)


def test_frames(test_ndxs: np.ndarray, protocol: str) -> np.ndarray:
    """0-based labelled frames of the test items: ``testNdxs - 1`` (``corrected``) or ``testNdxs - 2`` (``kbr``).

    Args:
        test_ndxs: the 1-based ``testNdxs`` of ``splits.mat``.
        protocol: ``kbr`` reproduces the authors' double decrement (negative = from the end); ``corrected``.
    """
    idx = np.asarray(test_ndxs, dtype=np.int64)
    return idx - (2 if protocol == "kbr" else 1)


def read_test_indices(path: Path) -> np.ndarray:
    """The 1-based ``testNdxs`` of ``splits.mat`` (any MATLAB version)."""
    if _is_hdf5(path):
        import h5py

        with h5py.File(path, "r") as f:
            idx = np.asarray(f["testNdxs"]).ravel()
    else:
        from scipy.io import loadmat

        idx = loadmat(path, variable_names=["testNdxs"])["testNdxs"].ravel()
    return idx.astype(np.int64)


def _readable(read, path: Path, *args):
    """``read(path, *args)``, with a corrupt or foreign MATLAB file as one ``ValueError`` naming ``path``."""
    from scipy.io.matlab import MatReadError

    try:
        return read(path, *args)
    except MissingDataset:
        raise
    except (MatReadError, OSError, KeyError, TypeError, ValueError) as e:  # h5py raises OSError and KeyError
        what = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: not a readable NYUD-v2 MATLAB file ({what})") from None


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None, protocol: str = "kbr") -> int:
    """Convert the NYU Depth v2 labelled test images into the targets NPZ ``out`` (images as PNGs beside it).

    Args:
        src: ``nyu_depth_v2_labeled.mat`` or its folder.
        out: the targets NPZ to write; images go to ``<out stem>_images/``.
        split: ``splits.mat`` (default: beside the labelled ``.mat``).
        limit: first N test images (0 or None for all).
        protocol: ``kbr`` (the authors' image set, one frame before each test index) or ``corrected``.

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
        ValueError: a corrupt ``.mat`` file (naming it).
    """
    from PIL import Image

    mat = src if src.is_file() else src / "nyu_depth_v2_labeled.mat"
    require(mat, "NYUD-v2 labelled .mat")
    split = Path(split) if split else mat.with_name("splits.mat")
    require(split, "NYUD-v2 splits.mat")
    idx = apply_limit(list(test_frames(_readable(read_test_indices, split), protocol)), limit)
    if not idx:
        raise MissingDataset(f"{split}: empty test split")
    images, depths, frames = _readable(read_labelled, mat, np.asarray(idx))
    img_dir = out.with_name(out.stem + "_images")
    img_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, img in zip(frames, images):
        p = img_dir / f"{i:05d}.png"
        Image.fromarray(np.ascontiguousarray(img)).save(p)
        paths.append(p)
    Ks = np.stack([intrinsics(*K_RGB)] * len(depths))
    save_targets(out, depths, Ks, images=paths, dataset="nyud", protocol=protocol)
    return len(depths)
