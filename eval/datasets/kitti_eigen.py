"""KITTI Eigen (697 test frames): ground truth from the raw velodyne scans, as Eigen, Garg and Monodepth2 made it.

Official layout (KITTI raw, the ``*_sync`` drives with their calibration)::

    SRC/2011_09_26/calib_cam_to_cam.txt      # R_rect_00, P_rect_02/03, K_02/03
    SRC/2011_09_26/calib_velo_to_cam.txt     # R, T: velodyne -> camera 0
    SRC/2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png
    SRC/2011_09_26/2011_09_26_drive_0002_sync/velodyne_points/data/0000000069.bin   # float32 (x, y, z, r)

The split file is monodepth2's ``splits/eigen/test_files.txt`` (697 lines ``DATE/DRIVE FRAME l``; default
``SRC/splits/eigen/test_files.txt``).

Each scan is projected with ``P_rect_0x . R_rect_00 . [R|T]_velo_to_cam`` into the stored image of camera x
(``l`` = 2, ``r`` = 3; its size is KITTI's ``S_rect_0x``): points behind the velodyne (x < 0) are dropped, pixel
= ``round(u) - 1``, ``round(v) - 1`` (the KITTI devkit's MATLAB offset), points outside the image dropped. This is
jspenmar/slowtv_monodepth ``src/devkits/kitti_raw.py`` (``load_depth_velodyne``, ``points2depth``,
``project_velo``), which is monodepth2's ``kitti_utils.generate_depth_map``. The protocol picks the rest
(``eval.protocol``: ``kitti_eigen_depth``, ``kitti_eigen_zbuffer``, ``kitti_K``):

- ``kbr``: the calibration is parsed as float32, as their ``load_calib`` (``kitti.read_calib``), so that every point
  lands in the pixel it lands in there (in float64 a few points a scan round into the next pixel); the depth of a
  point is the velodyne's forward distance ``x`` (``use_velo_depth``, which the authors'
  ``export_kitti_targets.py`` turns on for ``eigen`` only, "to match what original papers used"); points are
  written in file order (the last wins), then every group of points sharing the index ``y * (W - 1) + x - 1``
  (monodepth2's ``sub2ind``, which also merges the last column of a row with the first of the next) writes its
  nearest depth at the pixel of its first point. K = ``K_0x`` (the unrectified camera), as their export.
- ``corrected``: the calibration is read in float64, the depth is the camera's z, the nearest return wins at each
  pixel, and K = ``P_rect_0x``.

Scoring (``eval.targets.DATASETS['kitti_eigen']``, the authors' ``cfg/eval/kitti_eigen.yaml``): depth in
(0.001, 80) m, and the Garg crop under both protocols. Their config sets ``use_eigen_crop``, which their
slowtv_monodepth evaluator maps to the NYUD mask (the swapped flags of ``nyud_crop``; its 480x640 assertion would
stop on KITTI), so we apply the Garg crop as monodepth_benchmark's evaluator and monodepth2 do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, require, require_depth
from kbr.eval.datasets.kitti import calib_dtype, camera_K, find_split, read_calib, read_split
from kbr.eval.targets import save_targets


def read_velodyne(path: Path) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, reflectance`` of a KITTI velodyne ``.bin``.

    Raises:
        ValueError: the file is empty, or its size is not a whole number of points (one line naming the file).
    """
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size == 0:
        raise ValueError(f"{path}: an empty KITTI velodyne scan (0 bytes)")
    if raw.size % 4:
        raise ValueError(f"{path}: not a KITTI velodyne scan ({Path(path).stat().st_size} bytes is not a whole "
                         "number of float32 (x, y, z, reflectance) points)")
    return raw.reshape(-1, 4)


def velo_to_image(cam2cam: dict[str, np.ndarray], velo2cam: dict[str, np.ndarray], cam: str,
                  name: str = "calibration") -> np.ndarray:
    """(4, 4) float64 ``P_rect_0x . R_rect_00 . [R|T]``: velodyne points (homogeneous) to camera x's rectified pixels.

    Composed as the authors' ``load_depth_velodyne`` and ``project_velo`` do, in their order: ``P`` (made 4x4) times
    ``R_rect_00`` (in a 4x4 identity), times ``[R|T]``, which their ``T_from_Rt`` builds in the calibration's own
    type (float32 under ``kbr``, see ``kitti.read_calib``), times the identity; the products are float64.

    Args:
        cam2cam: a parsed ``calib_cam_to_cam.txt``.
        velo2cam: a parsed ``calib_velo_to_cam.txt``.
        cam: ``image_02`` or ``image_03``.
        name: what to call the files in the error.

    Raises:
        ValueError: an entry is missing or malformed.
    """
    need = {f"P_rect_{cam[-2:]}": (cam2cam, 12), "R_rect_00": (cam2cam, 9), "R": (velo2cam, 9), "T": (velo2cam, 3)}
    for key, (calib, size) in need.items():
        if calib.get(key) is None or calib[key].size != size:
            raise ValueError(f"{name}: no {key} ({size} numbers)")
    P = np.vstack((cam2cam[f"P_rect_{cam[-2:]}"].reshape(3, 4), np.array([[0.0, 0.0, 0.0, 1.0]])))
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    Tr = np.eye(4, dtype=velo2cam["R"].dtype)
    Tr[:3, :3], Tr[:3, 3] = velo2cam["R"].reshape(3, 3), velo2cam["T"]
    return (P @ R_rect) @ Tr @ np.eye(4)


def project_velodyne(points: np.ndarray, P: np.ndarray, hw: tuple[int, int], protocol: str = "corrected"
                     ) -> np.ndarray:
    """A sparse (H, W) float32 depth map from velodyne points; 0 = no return.

    Args:
        points: (N, 3+) velodyne ``x, y, z`` (metres; extra columns ignored).
        P: (4, 4) (or (3, 4)) projection from ``velo_to_image``.
        hw: the image size (H, W).
        protocol: ``kbr`` (velodyne x as the depth, the authors' duplicate handling) or ``corrected`` (camera z,
            the nearest return per pixel); see the module docstring.

    Returns:
        (H, W) float32 depth in metres.
    """
    h, w = hw
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    pts = pts[pts[:, 0] >= 0]  # in front of the velodyne
    P = np.asarray(P, dtype=np.float64)
    if P.shape == (3, 4):
        P = np.vstack((P, [0.0, 0.0, 0.0, 1.0]))
    proj = (P @ np.c_[pts, np.ones(len(pts))].T)[:3]  # (4, 4) @ (4, N), as the authors' project_velo
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(proj[0] / proj[2]) - 1
        v = np.round(proj[1] / proj[2]) - 1
    z = pts[:, 0] if protocol == "kbr" else proj[2]
    keep = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if protocol != "kbr":
        keep &= z > 0
    xs, ys, z = u[keep].astype(np.int64), v[keep].astype(np.int64), z[keep]
    depth = np.zeros(h * w, dtype=np.float64)
    flat = ys * w + xs
    if protocol != "kbr":
        depth[:] = np.inf
        np.minimum.at(depth, flat, z)
        depth[np.isinf(depth)] = 0
        return depth.reshape(h, w).astype(np.float32)
    # kbr: file order, the last point wins; then each group of one quirky index gets its nearest depth at the pixel
    # of its first point (monodepth2's / the authors' z-buffer)
    rev_first = np.unique(flat[::-1], return_index=True)[1]
    last = len(flat) - 1 - rev_first
    depth[flat[last]] = z[last]
    idx = ys * (w - 1) + xs - 1
    order = np.argsort(idx, kind="stable")
    _, starts, counts = np.unique(idx[order], return_index=True, return_counts=True)
    dup = counts > 1
    if dup.any():
        nearest = np.minimum.reduceat(z[order], starts)[dup]
        depth[flat[order[starts[dup]]]] = nearest
    return np.clip(depth, 0, None).reshape(h, w).astype(np.float32)


def _image_hw(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.height, im.width
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable image ({str(e).splitlines()[0] if str(e) else e!r})") from None


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = None, protocol: str = "kbr") -> int:
    """Convert the KITTI Eigen test split (raw velodyne ground truth) into the targets NPZ ``out``.

    Args:
        src: the KITTI raw root (dated folders with ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``).
        out: the targets NPZ to write.
        split: lines ``DATE/DRIVE FRAME [l|r]`` (default: ``splits/eigen/test_files.txt``).
        limit: first N items (0 or None for all).
        protocol: ``kbr`` or ``corrected`` (see the module docstring).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
        ValueError: a malformed split line, calibration, scan or image.
    """
    split = find_split(src, split, "eigen", "KITTI Eigen")
    depths, Ks, images = [], [], []
    calibs: dict[str, tuple[dict, dict]] = {}
    for seq, frame, cam in read_split(split, limit):
        date = Path(seq).parent.name
        if date not in calibs:
            dtype = calib_dtype(protocol)  # kbr: float32, as the authors' load_calib
            calibs[date] = (read_calib(require(src / date / "calib_cam_to_cam.txt", "KITTI calibration"), dtype),
                            read_calib(require(src / date / "calib_velo_to_cam.txt", "KITTI velodyne calibration"),
                                       dtype))
        cam2cam, velo2cam = calibs[date]
        image = require(src / seq / cam / "data" / f"{frame}.png", "KITTI image")
        scan = require(src / seq / "velodyne_points" / "data" / f"{frame}.bin", "KITTI velodyne scan")
        P = velo_to_image(cam2cam, velo2cam, cam, f"{src / date}/calib_*_to_cam.txt")
        depths.append(require_depth(project_velodyne(read_velodyne(scan), P, _image_hw(image), protocol), scan,
                                    "no return of this scan lands in the image in front of the camera"))
        Ks.append(camera_K(cam2cam, cam, protocol, str(src / date / "calib_cam_to_cam.txt")))
        images.append(image)
    if not depths:
        raise MissingDataset(f"{split}: empty split")
    save_targets(out, depths, np.stack(Ks), images=images, dataset="kitti_eigen", protocol=protocol)
    return len(depths)
