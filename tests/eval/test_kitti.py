"""KITTI Eigen (raw velodyne) and Eigen-Zhou on a tiny KITTI raw tree built here: calibration, a scan, images."""

import numpy as np
import pytest
from typer.testing import CliRunner

from kbr.eval.datasets import convert
from kbr.eval.targets import DATASETS, load_targets
from tests.helpers import write_png16, write_rgb

HW = (20, 40)
F, CX, CY, LEVER = 50.0, 19.5, 9.5, 0.27  # P_rect_02; the velodyne sits LEVER m behind the camera
DATE, DRIVE, FRAME = "2011_09_26", "2011_09_26_drive_0002_sync", 69


def kbr_cli(*args):
    from kbr.cli import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def velo_point(col: int, row: int, x: float) -> tuple[float, float, float, float]:
    """A velodyne point (forward x) that lands on pixel (col, row) after KITTI's ``round(.) - 1``."""
    z = x - LEVER  # camera depth
    return x, -(col + 1 - CX) * z / F, -(row + 1 - CY) * z / F, 0.5


# (col, row, velodyne x): a lone point; two points on one pixel (far first); the last column of row 3 and the first
# of row 4, which share monodepth2's index y*(W-1)+x-1; a point behind the velodyne and one outside the image
POINTS = [(5, 12, 10.0), (8, 15, 30.0), (8, 15, 20.0), (39, 3, 7.0), (0, 4, 9.0), (6, 6, -4.0), (45, 2, 10.0)]


def write_raw(src, points=POINTS):
    (src / DATE).mkdir(parents=True, exist_ok=True)
    (src / DATE / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 4.000000e+01 2.000000e+01\n"
        "K_02: 6.0e+01 0.0 2.1e+01 0.0 6.1e+01 1.1e+01 0.0 0.0 1.0\n"
        "R_rect_00: 1 0 0 0 1 0 0 0 1\n"
        f"P_rect_02: {F} 0 {CX} 0 0 {F} {CY} 0 0 0 1 0\n")
    # velodyne (x forward, y left, z up) -> camera (x right, y down, z forward)
    (src / DATE / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 {-LEVER}\n")
    seq = src / DATE / DRIVE
    write_rgb(seq / "image_02" / "data" / f"{FRAME:010d}.png", HW)
    (seq / "velodyne_points" / "data").mkdir(parents=True, exist_ok=True)
    np.array([velo_point(*p) for p in points], dtype=np.float32).tofile(
        seq / "velodyne_points" / "data" / f"{FRAME:010d}.bin")
    split = src / "splits" / "eigen" / "test_files.txt"
    split.parent.mkdir(parents=True, exist_ok=True)
    split.write_text(f"{DATE}/{DRIVE} {FRAME:010d} l\n")
    return split


def test_kitti_eigen_projects_the_velodyne(tmp_path):
    src = tmp_path / "kitti_raw"
    write_raw(src)
    assert convert("kitti_eigen", src, tmp_path / "kbr.npz") == 1
    k = load_targets(tmp_path / "kbr.npz")
    assert k.dataset == "kitti_eigen" and k.protocol == "kbr" and k.depth.shape == (1, *HW)
    kbr = k.depth[0]
    # kbr: the velodyne's forward distance; the nearer of two points on one pixel; the quirky index groups
    # (col 39, row 3) with (col 0, row 4): the group's nearest (7.0) goes to its first point's pixel, the other
    # pixel keeps its own point
    assert kbr[12, 5] == pytest.approx(10.0) and kbr[15, 8] == pytest.approx(20.0)
    assert kbr[3, 39] == pytest.approx(7.0) and kbr[4, 0] == pytest.approx(9.0)
    assert np.count_nonzero(kbr) == 4  # behind the velodyne and outside the image: dropped
    assert k.K[0, 0, 0] == pytest.approx(60.0) and k.K[0, 1, 2] == pytest.approx(11.0)  # K_02, as the authors
    convert("kitti_eigen", src, tmp_path / "fixed.npz", protocol="corrected")
    c = load_targets(tmp_path / "fixed.npz")
    assert c.protocol == "corrected" and c.K[0, 0, 0] == pytest.approx(F)  # P_rect_02
    fixed = c.depth[0]  # the camera's z, nearest return per pixel
    assert fixed[12, 5] == pytest.approx(10.0 - LEVER) and fixed[15, 8] == pytest.approx(20.0 - LEVER)
    assert fixed[3, 39] == pytest.approx(7.0 - LEVER) and fixed[4, 0] == pytest.approx(9.0 - LEVER)
    # a far point after the near one at the group's first pixel: kbr still writes the group's nearest there
    write_raw(src, [(39, 3, 7.0), (0, 4, 5.0), (39, 3, 12.0)])
    convert("kitti_eigen", src, tmp_path / "k2.npz")
    d = load_targets(tmp_path / "k2.npz").depth[0]
    assert d[3, 39] == pytest.approx(5.0) and d[4, 0] == pytest.approx(5.0)


def test_kitti_eigen_is_scored_with_the_garg_crop_and_80m():
    spec = DATASETS["kitti_eigen"]
    assert spec.max_depth == 80.0 and spec.crop_for("kbr") == "eigen" and spec.crop_for("corrected") == "eigen"
    assert DATASETS["kitti_eigen_zhou"].max_depth == 100.0 and DATASETS["kitti_eigen_zhou"].crop_for("kbr") == "none"
    assert DATASETS["nyud"].crop_for("kbr") == "eigen"  # the authors' swapped flags, elsewhere


def test_kitti_eigen_zhou_reads_the_improved_depth(tmp_path):
    src = tmp_path / "kitti_raw"
    write_raw(src)
    gt = np.zeros(HW, np.float32)
    gt[4:9, 3:30] = 12.5
    write_png16(src / "val" / DRIVE / "proj_depth" / "groundtruth" / "image_02" / f"{FRAME:010d}.png", gt, 256)
    split = src / "splits" / "eigen_zhou" / "test_files.txt"
    split.parent.mkdir(parents=True)
    split.write_text(f"{DATE}/{DRIVE} {FRAME} l\n")
    code, out = kbr_cli("eval", "convert", "kitti_eigen_zhou", src, "--out", tmp_path / "zhou.npz")
    assert code == 0, out
    t = load_targets(tmp_path / "zhou.npz")
    assert t.dataset == "kitti_eigen_zhou" and np.array_equal(t.depth[0], gt)


def test_bad_kitti_inputs_are_one_line_naming_the_file(tmp_path):
    src = tmp_path / "kitti_raw"
    split = write_raw(src)
    split.write_text(f"{DATE}/{DRIVE} {FRAME:010d} l\n{DATE}/{DRIVE} 00x69 l\n")
    code, out = kbr_cli("eval", "convert", "kitti_eigen", src, "--out", tmp_path / "x.npz")
    assert code == 2 and f"{split}:2: bad line" in out and "Traceback" not in out
    split.write_text(f"{DATE}/{DRIVE} {FRAME:010d} l\n")
    scan = src / DATE / DRIVE / "velodyne_points" / "data" / f"{FRAME:010d}.bin"
    scan.write_bytes(b"\0" * 10)
    code, out = kbr_cli("eval", "convert", "kitti_eigen", src, "--out", tmp_path / "x.npz")
    assert code == 2 and str(scan) in out and "not a KITTI velodyne scan" in out
    # a corrupt ground-truth PNG (Eigen-benchmark; TUM reads its PNGs the same way)
    png = src / "train" / DRIVE / "proj_depth" / "groundtruth" / "image_02" / f"{FRAME:010d}.png"
    png.parent.mkdir(parents=True)
    png.write_bytes(b"not a png")
    code, out = kbr_cli("eval", "convert", "kitti_eigen_benchmark", src, "--split", split, "--out", tmp_path / "b.npz")
    assert code == 2 and str(png) in out and "not a readable depth PNG" in out and len(out.strip().splitlines()) == 1


def test_convert_help_points_at_the_layouts():
    from pathlib import Path

    code, out = kbr_cli("eval", "convert", "--help")
    assert code == 0 and "docs/datasets.md" in out and "kitti_eigen_zhou" in out
    doc = (Path(__file__).parents[2] / "docs" / "datasets.md").read_text()
    assert all(f"`{name}`" in doc for name in ("kitti_eigen", "kitti_eigen_zhou", "ddad", "nyud", "mannequin"))


def test_kitti_eigen_scores_inside_the_garg_crop(tmp_path):
    from kbr.eval.predict import save_preds
    from kbr.eval.runner import run_score

    src = tmp_path / "kitti_raw"
    write_raw(src)
    convert("kitti_eigen", src, tmp_path / "t.npz")
    save_preds(tmp_path / "p.npz", np.ones((1, 10, 20)))
    r = run_score(tmp_path / "p.npz", tmp_path / "t.npz", align="median")
    # of the four returns, the two at the image's edge columns fall outside the crop
    assert r["config"]["crop"] == "eigen" and r["config"]["max_depth"] == 80.0
    assert r["per_image"][0]["n_pixels"] == 2 and r["metrics"]["abs_rel"] == pytest.approx(37.5)  # 15 m vs 10, 20


# The public 2011_09_26 calibration of KITTI raw (calib_cam_to_cam.txt, calib_velo_to_cam.txt), the rows read here.
CAM_TO_CAM_0926 = (
    "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
    "K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 0.000000e+00 "
    "1.000000e+00\n"
    "R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 "
    "4.351614e-03 9.999631e-01\n"
    "S_rect_02: 1.242000e+03 3.750000e+02\n"
    "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
    "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n")
VELO_TO_CAM_0926 = (
    "calib_time: 15-Mar-2012 11:37:16\n"
    "R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 "
    "1.480755e-02\nT: -4.069766e-03 -7.631618e-02 -2.717806e-01\n")
# velodyne returns (float32) that the calibration in float64 puts one pixel away from where float32 puts them
BORDERLINE = [(68.09539031982422, 17.180089950561523, 0.28688883781433105),  # row 177 in float64, 178 in float32
              (31.289073944091797, -11.762850761413574, 0.5364225506782532),  # column 883 / 884
              (33.246185302734375, 21.277347564697266, -0.4249134659767151),  # column 144 / 145
              (66.40049743652344, -13.80692195892334, 0.2300264835357666)]  # row 174 / 175


def authors_eigen_depth(src, frame: str) -> np.ndarray:
    """slowtv_monodepth src/devkits/kitti_raw.py as written: load_dict (float32), T_from_Rt (float32, in torch
    there), load_depth_velodyne -> points2depth -> project_velo with use_velo_depth, then the Counter z-buffer."""
    from collections import Counter

    def load_dict(path):
        return {line.split()[0].strip(":"): np.array(line.split()[1:], dtype=np.float32)
                for line in path.read_text().splitlines()[1:]}

    cam2cam, velo2cam = load_dict(src / DATE / "calib_cam_to_cam.txt"), load_dict(src / DATE / "calib_velo_to_cam.txt")
    P = np.vstack((cam2cam["P_rect_02"].reshape(3, 4), np.array([0, 0, 0, 1], dtype=float)[None]))
    Pi = np.eye(4)
    Pi[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    Pi = P @ Pi
    Tr = np.eye(4, dtype=np.float32)
    Tr[:3, :3], Tr[:3, 3] = velo2cam["R"].reshape(3, 3), velo2cam["T"]
    w, h = cam2cam["S_rect_02"].astype(int)
    pts = np.fromfile(src / DATE / DRIVE / "velodyne_points" / "data" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)
    pts[:, 3] = 1.0
    img = (Pi @ Tr @ np.eye(4) @ pts.T)[:3]
    img[:2] /= img[-1][None]
    img[2] = pts[:, 0]
    img[:2] = img[:2].round() - 1
    valid = (img[0] >= 0) & (img[0] < w) & (img[1] >= 0) & (img[1] < h) & (pts[:, 0] >= 0)
    img = img.T[valid]
    xs, ys = img[:, :2].T.astype(int)
    depth = np.zeros((h, w), dtype=np.float32)
    depth[ys, xs] = img[:, 2]
    idxs = ys * (w - 1) + xs - 1
    for idx in (i for i, c in Counter(idxs).items() if c > 1):
        first = np.where(idxs == idx)[0]
        depth[ys[first[0]], xs[first[0]]] = img[first, 2].min()
    return depth.clip(min=0)


def test_kitti_eigen_kbr_is_pixel_identical_to_the_authors_on_real_calibration(tmp_path):
    src = tmp_path / "kitti_raw"
    write_raw(src)
    (src / DATE / "calib_cam_to_cam.txt").write_text(CAM_TO_CAM_0926)
    (src / DATE / "calib_velo_to_cam.txt").write_text(VELO_TO_CAM_0926)
    write_rgb(src / DATE / DRIVE / "image_02" / "data" / f"{FRAME:010d}.png", (375, 1242))
    rng = np.random.default_rng(0)  # a scan-like cloud (some behind, some outside the image), the borderline points
    cloud = np.c_[rng.uniform(-5, 80, 3000), rng.uniform(-30, 30, 3000), rng.uniform(-2.5, 1.5, 3000)]
    pts = np.r_[cloud, BORDERLINE]
    np.c_[pts, np.full(len(pts), 0.5)].astype(np.float32).tofile(
        src / DATE / DRIVE / "velodyne_points" / "data" / f"{FRAME:010d}.bin")
    convert("kitti_eigen", src, tmp_path / "kbr.npz")
    ours = load_targets(tmp_path / "kbr.npz").depth[0]
    theirs = authors_eigen_depth(src, f"{FRAME:010d}")
    assert np.count_nonzero(theirs) > 500 and np.array_equal(ours, theirs)
    # the same projection with the calibration in float64 moves the borderline points into other pixels
    from kbr.eval.datasets.kitti import read_calib
    from kbr.eval.datasets.kitti_eigen import project_velodyne, velo_to_image

    def depth_with(dtype, points):
        P = velo_to_image(read_calib(src / DATE / "calib_cam_to_cam.txt", dtype),
                          read_calib(src / DATE / "calib_velo_to_cam.txt", dtype), "image_02")
        return project_velodyne(np.asarray(points, np.float32), P, (375, 1242), "kbr")

    f64, f32 = depth_with(np.float64, BORDERLINE), depth_with(np.float32, BORDERLINE)
    assert np.count_nonzero(f32) == np.count_nonzero(f64) == 4 and not ((f64 > 0) & (f32 > 0)).any()
    assert (theirs[f32 > 0] > 0).all() and not np.array_equal(depth_with(np.float64, pts), theirs)
