"""KITTI Eigen-Benchmark and Eigen-Zhou: test frames with the depth benchmark's improved ground truth.

The raw-velodyne Eigen split is in ``eval.datasets.kitti_eigen``.

Official layout (KITTI raw + the depth-prediction benchmark's ``data_depth_annotated.zip``)::

    SRC/2011_09_26/calib_cam_to_cam.txt                                  # P_rect_02, P_rect_03
    SRC/2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png
    DEPTH/{train,val}/2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/0000000069.png

``DEPTH`` defaults to ``SRC`` (also tried: ``SRC/data_depth_annotated``, ``SRC/depth_benchmark``, and the
drive folder directly). Ground-truth PNGs are uint16, depth = value / 256, 0 = no LiDAR point.
The split file (monodepth2's ``splits/eigen_benchmark/test_files.txt``, 652 lines) reads::

    2011_09_26/2011_09_26_drive_0002_sync 0000000069 l

Intrinsics: ``protocol="kbr"`` stores ``K_02``/``K_03`` of ``calib_cam_to_cam.txt``, the unrectified camera, as
the authors' export does (jspenmar/monodepth_benchmark ``api/data/export_kitti_targets.py``:
``Ks.append(cam2cam[f'K_0{cam}'])``); ``corrected`` stores ``P_rect_02``/``P_rect_03``, the rectified camera
the annotated depth maps are in.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, apply_limit, read_png_depth, require
from kbr.eval.geometry import intrinsics
from kbr.eval.targets import save_targets

CAMS = {"l": "image_02", "r": "image_03", "2": "image_02", "3": "image_03"}


def read_calib(path: Path, dtype=np.float64) -> dict[str, np.ndarray]:
    """Parse a KITTI ``calib_*.txt`` (``KEY: v1 v2 ...``) into arrays of ``dtype`` (non-numeric keys skipped).

    ``calib_dtype(protocol)`` gives the type: float32 under ``kbr``, as the authors' ``src/devkits/kitti_raw.py``
    ``load_dict`` parses every calibration, float64 under ``corrected``.
    """
    out = {}
    for line in Path(path).read_text().splitlines():
        key, _, vals = line.partition(":")
        try:
            out[key.strip()] = np.array(vals.split(), dtype=dtype)
        except ValueError:
            continue
    return out


def calib_dtype(protocol: str):
    """The type KITTI calibrations are parsed in: float32 under ``kbr`` (the authors' ``load_calib``), else float64."""
    return np.float32 if protocol == "kbr" else np.float64


def find_depth(depth_roots: list[Path], drive: str, cam: str, frame: str) -> Path | None:
    """The first ground-truth depth PNG of ``drive``/``cam``/``frame`` under the roots (and their train/val)."""
    rel = Path(drive) / "proj_depth" / "groundtruth" / cam / f"{frame}.png"
    for root in depth_roots:
        for sub in ("", "train", "val"):
            p = root / sub / rel
            if p.is_file():
                return p
    return None


def camera_K(calib: dict[str, np.ndarray], cam: str, protocol: str, name: str = "calib_cam_to_cam.txt") -> np.ndarray:
    """(4, 4) intrinsics of camera ``cam`` (``image_02``/``image_03``) under ``protocol``.

    Args:
        calib: a parsed ``calib_cam_to_cam.txt`` (``read_calib``).
        cam: ``image_02`` or ``image_03``.
        protocol: ``kbr``: the unrectified ``K_0x`` (the authors' export); ``corrected``: ``P_rect_0x``.
        name: what to call the file in the error.

    Raises:
        ValueError: the entry is missing or malformed.
    """
    key = f"K_{cam[-2:]}" if protocol == "kbr" else f"P_rect_{cam[-2:]}"
    M = calib.get(key)
    if M is None or M.size != (9 if protocol == "kbr" else 12):
        raise ValueError(f"{name}: no {key} (protocol {protocol})")
    M = M.reshape(3, -1)
    K = intrinsics(M[0, 0], M[1, 1], M[0, 2], M[1, 2])
    K[0, 1] = M[0, 1]
    return K


def read_split(split: Path, limit: int | None = None) -> list[tuple[str, str, str]]:
    """The items ``(DATE/DRIVE, frame as 10 digits, image_02|image_03)`` of a KITTI split file.

    Lines read ``DATE/DRIVE FRAME [l|r]`` (monodepth2's ``splits/*/test_files.txt``); blank and ``#`` lines are
    skipped.

    Raises:
        ValueError: a malformed line (one line naming the file, the line number and the line).
    """
    items = []
    for no, line in enumerate(Path(split).read_text(encoding="latin-1").splitlines(), 1):
        row = line.split()
        if not row or row[0].startswith("#"):
            continue
        cam = CAMS.get(row[2] if len(row) > 2 else "l")
        if len(row) < 2 or not row[1].isdigit() or cam is None or "/" not in row[0]:
            raise ValueError(f"{split}:{no}: bad line {line.strip()!r} (expected 'DATE/DRIVE FRAME [l|r]', "
                             "e.g. '2011_09_26/2011_09_26_drive_0002_sync 0000000069 l')")
        items.append((row[0], f"{int(row[1]):010d}", cam))
    return apply_limit(items, limit)


def find_split(src: Path, split: Path | None, name: str, what: str) -> Path:
    """``split``, or ``SRC/splits/<name>/test_files.txt``; raises ``MissingDataset`` naming ``what``."""
    split = Path(split) if split else src / "splits" / name / "test_files.txt"
    if not split.is_file():
        raise MissingDataset(f"{what} split file not found: {split} (pass --split test_files.txt)")
    return split


def _convert_annotated(src: Path, out: Path, split: Path | None, limit: int | None, depth_root: str | None,
                       protocol: str, dataset: str, split_name: str, what: str) -> int:
    split = find_split(src, split, split_name, what)
    roots = [Path(depth_root)] if depth_root else []
    roots += [src, src / "data_depth_annotated", src / "depth_benchmark"]
    depths, Ks, images = [], [], []
    calibs: dict[str, dict] = {}
    for seq, frame, cam in read_split(split, limit):
        date, drive = Path(seq).parent.name, Path(seq).name
        if date not in calibs:
            calibs[date] = read_calib(require(src / date / "calib_cam_to_cam.txt", "KITTI calibration"),
                                      calib_dtype(protocol))
        image = require(src / seq / cam / "data" / f"{frame}.png", "KITTI image")
        gt = find_depth(roots, drive, cam, frame) or find_depth(roots, seq, cam, frame)
        if gt is None:
            raise MissingDataset(f"KITTI ground truth for {seq} {frame} ({cam}) not found under "
                                 f"{', '.join(map(str, roots))} (unpack data_depth_annotated.zip)")
        depths.append(read_png_depth(gt, 256.0))
        Ks.append(camera_K(calibs[date], cam, protocol, str(src / date / "calib_cam_to_cam.txt")))
        images.append(image)
    if not depths:
        raise MissingDataset(f"{split}: empty split")
    save_targets(out, depths, np.stack(Ks), images=images, dataset=dataset, protocol=protocol)
    return len(depths)


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None,
            depth_root: str | None = None, protocol: str = "kbr") -> int:
    """Convert the KITTI Eigen-Benchmark frames with improved ground truth into the targets NPZ ``out``.

    Args:
        src: the KITTI raw root (dated folders with ``calib_cam_to_cam.txt``).
        out: the targets NPZ to write.
        split: lines ``DATE/DRIVE FRAME [l|r]`` (default: ``splits/eigen_benchmark/test_files.txt``).
        limit: first N items (0 or None for all).
        depth_root: the annotated-depth root, tried before the defaults under ``src``.
        protocol: ``kbr`` (``K_0x``, as the authors) or ``corrected`` (``P_rect_0x``).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
        ValueError: a malformed split line, calibration or depth PNG.
    """
    return _convert_annotated(src, out, split, limit, depth_root, protocol, "kitti_eigen_benchmark",
                              "eigen_benchmark", "KITTI Eigen-Benchmark")


def convert_zhou(src: Path, out: Path, split: Path | None = None, limit: int | None = None,
                 depth_root: str | None = None, protocol: str = "kbr") -> int:
    """Convert the KITTI Eigen-Zhou test frames (700) with the benchmark's improved ground truth.

    The authors' export (jspenmar/monodepth_benchmark ``api/data/export_kitti_targets.py --split eigen_zhou``)
    reads the annotated depth maps, not the raw velodyne, for every split but ``eigen``; the split file is their
    ``api/data/splits_kitti/eigen_zhou/test_files.txt`` (same line format). Scored up to 100 m without a crop
    (``cfg/eval/kitti_eigen_zhou.yaml``). Arguments as ``convert``; the default split is
    ``splits/eigen_zhou/test_files.txt``.
    """
    return _convert_annotated(src, out, split, limit, depth_root, protocol, "kitti_eigen_zhou", "eigen_zhou",
                              "KITTI Eigen-Zhou")
