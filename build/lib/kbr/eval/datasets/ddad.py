"""DDAD (Guizilini et al. 2020), validation split, front camera, depth projected from the LiDAR.

Official layout (TRI's DGP format, ``DDAD.tar``)::

    SRC/ddad_train_val/ddad.json                       # {"scene_splits": {"0": train, "1": val}} of scene JSONs
    SRC/ddad_train_val/000150/scene_<sha>.json         # samples (datum keys + calibration key) and data
    SRC/ddad_train_val/000150/calibration/<sha>.json   # names, intrinsics {fx, fy, cx, cy, skew}, extrinsics
    SRC/ddad_train_val/000150/rgb/CAMERA_01/<ts>.png
    SRC/ddad_train_val/000150/point_cloud/LIDAR/<ts>.npz   # 'data': (N, >=3) X, Y, Z in the LiDAR frame

A datum's ``pose`` is its sensor-to-world transform; a point goes LiDAR -> world -> camera
(``inv(pose_cam) @ pose_lidar``), falling back to the calibration extrinsics (sensor-to-vehicle) when a
datum has no pose. KBR scores the first 1000 validation samples; that is the default ``limit`` here
(``--limit 0`` for all).

The projection follows the protocol. ``kbr`` renders as DGP's ``generate_depth_map`` does
(TRI-ML dgp ``dgp/utils/camera.py``, which the authors' ``src/devkits/ddad.py`` calls through
``SynchronizedSceneDataset(generate_depth_from_datum='lidar')``): pixel = the projection truncated to an integer
(``astype(int)``), and where several points land on one pixel the last one in the point cloud wins.
``corrected`` rounds to the nearest pixel and keeps the nearest point (a z-buffer).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets import MissingDataset, read_json, read_npy, require
from kbr.eval.geometry import intrinsics
from kbr.eval.targets import save_targets

SPLITS = {"train": "0", "val": "1"}


def pose_matrix(pose: dict | None) -> np.ndarray:
    """(4, 4) from a DGP pose ``{"translation": {x, y, z}, "rotation": {qw, qx, qy, qz}}`` (identity if None)."""
    T = np.eye(4)
    if not pose:
        return T
    r, t = pose.get("rotation", {}), pose.get("translation", {})
    w, x, y, z = (float(r.get(k, d)) for k, d in (("qw", 1.0), ("qx", 0.0), ("qy", 0.0), ("qz", 0.0)))
    n = np.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = [float(t.get(k, 0.0)) for k in ("x", "y", "z")]
    return T


def project_points(points: np.ndarray, K: np.ndarray, hw: tuple[int, int], protocol: str = "corrected") -> np.ndarray:
    """Sparse depth map from camera-frame points.

    Args:
        points: (N, 3) camera-frame points (z forward).
        K: (4, 4) intrinsics.
        hw: (H, W) of the image.
        protocol: ``corrected``: nearest pixel, nearest point per pixel (z-buffer); ``kbr``: DGP's renderer,
            truncated pixel coordinates (skew ignored, as ``cv2.projectPoints``), the last point per pixel.

    Returns:
        (H, W) float32 depth, 0 where no point lands.
    """
    h, w = hw
    pts = points[points[:, 2] > 0]
    z = pts[:, 2]
    if protocol == "kbr":
        u = (K[0, 0] * pts[:, 0] / z + K[0, 2]).astype(np.int64)  # truncation toward zero, as astype(int)
        v = (K[1, 1] * pts[:, 1] / z + K[1, 2]).astype(np.int64)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        depth = np.zeros((h, w), dtype=np.float32)
        depth[v[ok], u[ok]] = z[ok]  # repeated pixels: the last assignment stays, as in dgp
        return depth
    u = np.round(K[0, 0] * pts[:, 0] / z + K[0, 1] * pts[:, 1] / z + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * pts[:, 1] / z + K[1, 2]).astype(np.int64)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z = u[ok], v[ok], z[ok]
    depth = np.full(h * w, np.inf, dtype=np.float64)
    np.minimum.at(depth, v * w + u, z)
    depth[~np.isfinite(depth)] = 0
    return depth.reshape(h, w).astype(np.float32)


def _datum(d: dict) -> tuple[str, dict]:
    datum = d.get("datum", {})
    kind = "image" if "image" in datum else "point_cloud" if "point_cloud" in datum else None
    return kind, datum.get(kind, {}) if kind else {}


def convert(src: Path, out: Path, split: Path | None = None, limit: int | None = 1000, camera: str = "CAMERA_01",
            lidar: str = "LIDAR", mode: str = "val", protocol: str = "kbr") -> int:
    """Convert DDAD's camera images and projected LiDAR depth into the targets NPZ ``out``.

    Args:
        src: the DDAD root (holding ``ddad_train_val/``, or that folder itself).
        out: the targets NPZ to write.
        split: the split JSON (default: ``ddad_train_val/ddad.json``).
        limit: first N samples (KBR: 1000; 0 or None for all).
        camera: camera datum name.
        lidar: LiDAR datum name.
        mode: scene split, ``train``, ``val`` or a split key of the JSON.
        protocol: ``kbr`` (DGP's truncating, last-point renderer) or ``corrected`` (rounded, z-buffered).

    Returns:
        The number of items written.

    Raises:
        MissingDataset: a file of the official layout is not there.
    """
    from PIL import Image

    root = src / "ddad_train_val" if (src / "ddad_train_val").is_dir() else src
    index = Path(split) if split else root / "ddad.json"
    require(index, "DDAD ddad.json")
    splits = read_json(index).get("scene_splits", {})
    if SPLITS.get(mode, mode) not in splits:
        raise MissingDataset(f"{index}: no scene split {mode!r} (has {sorted(splits)})")
    scene_files = splits[SPLITS.get(mode, mode)].get("filenames", [])
    depths, Ks, images = [], [], []
    for rel in scene_files:
        scene_path = require(index.parent / rel, "DDAD scene JSON")
        scene = read_json(scene_path)
        data = {d["key"]: d for d in scene.get("data", [])}
        calibs: dict[str, dict] = {}
        for sample in scene.get("samples", []):
            cam = lid = None
            for key in sample.get("datum_keys", []):
                d = data.get(key)
                if d is None:
                    continue
                name = d.get("id", {}).get("name", "")
                if name.lower() == camera.lower():
                    cam = d
                elif name.lower() == lidar.lower():
                    lid = d
            if cam is None or lid is None:
                continue
            ckey = sample.get("calibration_key")
            if ckey not in calibs:
                calibs[ckey] = read_json(require(scene_path.parent / "calibration" / f"{ckey}.json",
                                                  "DDAD calibration"))
            calib = calibs[ckey]
            names = [n.lower() for n in calib.get("names", [])]
            if camera.lower() not in names:
                raise ValueError(f"{ckey}.json: no calibration for {camera}")
            ci = names.index(camera.lower())
            intr = calib["intrinsics"][ci]
            K = intrinsics(intr["fx"], intr["fy"], intr["cx"], intr["cy"])
            K[0, 1] = float(intr.get("skew", 0.0))
            _, img = _datum(cam)
            _, pc = _datum(lid)
            image = require(scene_path.parent / img["filename"], "DDAD image")
            if "height" in img and "width" in img:
                hw = (int(img["height"]), int(img["width"]))
            else:
                with Image.open(image) as im:
                    hw = (im.height, im.width)
            pts = read_npy(require(scene_path.parent / pc["filename"], "DDAD point cloud"), "data")
            pts = np.asarray(pts, dtype=np.float64)[:, :3]
            if "pose" in img and "pose" in pc:
                T = np.linalg.inv(pose_matrix(img["pose"])) @ pose_matrix(pc["pose"])
            else:
                li = names.index(lidar.lower())
                T = np.linalg.inv(pose_matrix(calib["extrinsics"][ci])) @ pose_matrix(calib["extrinsics"][li])
            cam_pts = pts @ T[:3, :3].T + T[:3, 3]
            depths.append(project_points(cam_pts, K, hw, protocol))
            Ks.append(K)
            images.append(image)
            if limit and len(depths) >= limit:
                break
        if limit and len(depths) >= limit:
            break
    if not depths:
        raise MissingDataset(f"DDAD: no {camera}+{lidar} samples in split {mode!r} of {index}")
    save_targets(out, depths, np.stack(Ks), images=images, dataset="ddad", protocol=protocol)
    return len(depths)
