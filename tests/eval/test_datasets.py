"""Each converter on a tiny fixture tree written in the official layout."""

import json

import numpy as np
import pytest
from PIL import Image

from kbr.eval.datasets import CONVERTERS, MissingDataset, convert
from kbr.eval.targets import load_targets
from tests.helpers import write_png16, write_rgb


def depth_map(hw, seed=0, lo=1.0, hi=20.0):
    return np.random.default_rng(seed).uniform(lo, hi, hw).astype(np.float32)


def test_kitti_eigen_benchmark(tmp_path):
    src = tmp_path / "kitti_raw"
    lines = []
    for date, drive, frame, hw in (("2011_09_26", "2011_09_26_drive_0002_sync", 69, (12, 40)),
                                   ("2011_10_03", "2011_10_03_drive_0047_sync", 5, (11, 38))):
        (src / date).mkdir(parents=True)
        (src / date / "calib_cam_to_cam.txt").write_text(
            "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
            "K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 "
            "0.000000e+00 1.000000e+00\n"
            "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
            "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n")
        write_rgb(src / date / drive / "image_02" / "data" / f"{frame:010d}.png", hw)
        gt = depth_map(hw) * (np.random.default_rng(1).random(hw) > 0.5)
        write_png16(src / "train" / drive / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png", gt, 256)
        lines.append(f"{date}/{drive} {frame:010d} l")
    split = tmp_path / "test_files.txt"
    split.write_text("\n".join(lines) + "\n")
    n = convert("kitti_eigen_benchmark", src, tmp_path / "kitti.npz", split=split, protocol="corrected")
    t = load_targets(tmp_path / "kitti.npz")
    assert n == 2 and t.dataset == "kitti_eigen_benchmark" and t.cloud and t.protocol == "corrected"
    assert t.depth.shape == (2, 12, 40) and t.shape.tolist() == [[12, 40], [11, 38]]
    gt = np.round(depth_map((12, 40)) * (np.random.default_rng(1).random((12, 40)) > 0.5) * 256) / 256
    assert np.allclose(t.item(0)[0], gt, atol=1e-6)
    # corrected: the rectified camera the annotated depth is in
    assert t.K[0, 0, 0] == pytest.approx(721.5377) and t.K[0, 1, 2] == pytest.approx(172.854)
    # kbr (the default): the unrectified K_02, as the authors' export_kitti_targets.py stores it
    convert("kitti_eigen_benchmark", src, tmp_path / "kbr.npz", split=split)
    k = load_targets(tmp_path / "kbr.npz")
    assert k.protocol == "kbr" and np.array_equal(k.depth, t.depth)
    assert k.K[0, 0, 0] == pytest.approx(959.791) and k.K[0, 1, 1] == pytest.approx(956.9251)
    assert k.K[0, 0, 2] == pytest.approx(696.0217) and k.K[0, 1, 2] == pytest.approx(224.1806)
    with pytest.raises(MissingDataset, match="split file"):
        convert("kitti_eigen_benchmark", src, tmp_path / "x.npz")
    (src / "2011_09_26" / "calib_cam_to_cam.txt").write_text("P_rect_02: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match="no K_02"):
        convert("kitti_eigen_benchmark", src, tmp_path / "y.npz", split=split)


def test_syns_patches(tmp_path):
    src = tmp_path / "syns_patches"
    (src / "splits").mkdir(parents=True)
    (src / "splits" / "val_files.txt").write_text("01 00.png\n01 01.png\n")
    (src / "splits" / "test_files.txt").write_text("02 00.png\n")
    hw = (376, 1242)
    for name in ("00", "01"):
        write_rgb(src / "01" / "images" / f"{name}.png", hw)
        (src / "01" / "depths").mkdir(parents=True, exist_ok=True)
        np.save(src / "01" / "depths" / f"{name}.npy", depth_map(hw))
        (src / "01" / "edges").mkdir(parents=True, exist_ok=True)
        Image.fromarray((np.eye(376, 1242) * 255).astype(np.uint8)).save(src / "01" / "edges" / f"{name}.png")
    write_rgb(src / "02" / "images" / "00.png", (8, 8))
    assert convert("syns_patches", src, tmp_path / "syns.npz") == 2
    t = load_targets(tmp_path / "syns.npz")
    assert t.dataset == "syns_val" and t.spec.size == (192, 640)  # val and test are two datasets
    assert t.edge.shape == (2, 376, 1242) and t.edge[0].sum() == 376
    assert t.K[0, 0, 2] == 621 and t.K[0, 1, 2] == 188
    assert t.K[0, 0, 0] == pytest.approx(621 / np.tan(np.radians(84.10) / 2))
    assert convert("syns_val", src, tmp_path / "val.npz") == 2
    assert load_targets(tmp_path / "val.npz").dataset == "syns_val"
    with pytest.raises(MissingDataset, match="withheld"):
        convert("syns_test", src, tmp_path / "test.npz")
    # a test split with its depth (the authors' own copy) converts to the syns_test dataset
    (src / "02" / "depths").mkdir(parents=True)
    np.save(src / "02" / "depths" / "00.npy", depth_map((8, 8)))
    assert convert("syns_patches", src, tmp_path / "test.npz", mode="test") == 1
    assert load_targets(tmp_path / "test.npz").dataset == "syns_test"
    # an old targets NPZ that says syns_patches is the val split
    with np.load(tmp_path / "syns.npz") as z:
        np.savez(tmp_path / "old.npz", **{**dict(z), "dataset": np.array("syns_patches")})
    assert load_targets(tmp_path / "old.npz").dataset == "syns_val"


def _pose(t, q=(1, 0, 0, 0)):
    return {"translation": dict(zip("xyz", t)), "rotation": dict(zip(("qw", "qx", "qy", "qz"), q))}


def test_ddad_projects_lidar_into_the_camera(tmp_path):
    root = tmp_path / "ddad" / "ddad_train_val"
    scene_dir = root / "000150"
    hw, fx, cx, cy = (20, 30), 25.0, 15.0, 10.0
    K = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1]])
    # camera-frame points at known pixels, moved into a LiDAR frame rotated 90 deg about z and shifted
    pix = [(3, 4, 5.0), (17, 12, 9.0), (25, 2, 30.0)]
    pc = np.array([d * np.linalg.inv(K) @ [u, v, 1] for u, v, d in pix])
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    lidar_pose = _pose((0.5, -0.2, -1.0), (c, 0, 0, s))
    from kbr.eval.datasets.ddad import pose_matrix

    T_wl = pose_matrix(lidar_pose)
    pl = (np.linalg.inv(T_wl) @ np.c_[pc, np.ones(3)].T).T[:, :3]
    pl = np.r_[pl, [[0, 0, -50.0]]]  # a point behind the camera
    (scene_dir / "point_cloud" / "LIDAR").mkdir(parents=True)
    np.savez(scene_dir / "point_cloud" / "LIDAR" / "155.npz", data=np.c_[pl, np.ones(len(pl))].astype(np.float32))
    write_rgb(scene_dir / "rgb" / "CAMERA_01" / "155.png", hw)
    (scene_dir / "calibration").mkdir()
    (scene_dir / "calibration" / "cal1.json").write_text(json.dumps({
        "names": ["CAMERA_01", "LIDAR"],
        "intrinsics": [{"fx": fx, "fy": fx, "cx": cx, "cy": cy, "skew": 0.0}, {}],
        "extrinsics": [_pose((0, 0, 0)), _pose((0, 0, 0))]}))
    scene = {"samples": [{"datum_keys": ["k_cam", "k_lidar"], "calibration_key": "cal1"}],
             "data": [{"key": "k_cam", "id": {"name": "CAMERA_01"},
                       "datum": {"image": {"filename": "rgb/CAMERA_01/155.png", "height": hw[0], "width": hw[1],
                                           "pose": _pose((0, 0, 0))}}},
                      {"key": "k_lidar", "id": {"name": "LIDAR"},
                       "datum": {"point_cloud": {"filename": "point_cloud/LIDAR/155.npz", "pose": lidar_pose}}}]}
    (scene_dir / "scene_abc.json").write_text(json.dumps(scene))
    (root / "ddad.json").write_text(json.dumps({"scene_splits": {"0": {"filenames": []},
                                                                 "1": {"filenames": ["000150/scene_abc.json"]}}}))
    assert convert("ddad", tmp_path / "ddad", tmp_path / "ddad.npz", protocol="corrected") == 1
    t = load_targets(tmp_path / "ddad.npz")
    assert t.depth.shape == (1, 20, 30) and (t.depth > 0).sum() == 3
    for u, v, d in pix:
        assert t.depth[0, v, u] == pytest.approx(d, rel=1e-5)
    assert t.K[0, 0, 0] == fx and t.spec.size == (416, 640)  # DDAD is predicted at 416x640


def test_ddad_kbr_renders_as_dgp():
    from kbr.eval.datasets.ddad import project_points

    K = np.array([[10.0, 0, 5, 0], [0, 10, 4, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    # pixel (u, v) = (2.7, 1.2) and, on one pixel, a near point then a farther one (later in the file)
    pts = np.array([[-0.23, -0.28, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 5.0]])
    kbr = project_points(pts, K, (8, 10), "kbr")
    fixed = project_points(pts, K, (8, 10), "corrected")
    assert kbr[1, 2] == pytest.approx(1.0) and fixed[1, 3] == pytest.approx(1.0)  # truncated vs rounded
    assert kbr[4, 5] == pytest.approx(5.0) and fixed[4, 5] == pytest.approx(2.0)  # last point vs nearest


def test_diode(tmp_path):
    scan = tmp_path / "diode" / "val" / "indoors" / "scene_00019" / "scan_00183"
    scan.mkdir(parents=True)
    stem = "00019_00183_indoors_000_010"
    hw = (768 // 16, 1024 // 16)
    write_rgb(scan / f"{stem}.png", hw)
    d = depth_map(hw)
    mask = np.random.default_rng(2).random(hw) > 0.4
    np.save(scan / f"{stem}_depth.npy", d[..., None])
    np.save(scan / f"{stem}_depth_mask.npy", mask.astype(np.float32))
    assert convert("diode_indoors", tmp_path / "diode", tmp_path / "di.npz") == 1
    t = load_targets(tmp_path / "di.npz")
    assert t.dataset == "diode_indoors" and t.cloud is False
    assert np.array_equal(t.depth[0], d * mask)
    with pytest.raises(MissingDataset, match="outdoor"):
        convert("diode_outdoor", tmp_path / "diode", tmp_path / "do.npz")


def _write_tagged(path, *arrays):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.array([202021.25], "<f4").tofile(f)
        for a in arrays:
            a.tofile(f)


def test_sintel(tmp_path):
    src = tmp_path / "sintel"
    hw = (9, 16)
    d = depth_map(hw)
    _write_tagged(src / "training" / "depth" / "alley_1" / "frame_0001.dpt", np.array([16, 9], "<i4"), d.astype("<f4"))
    M = np.array([[688.0, 0, 511.5], [0, 688.0, 217.5], [0, 0, 1]], "<f8")
    _write_tagged(src / "training" / "camdata_left" / "alley_1" / "frame_0001.cam", M, np.eye(3, 4, dtype="<f8"))
    write_rgb(src / "training" / "final" / "alley_1" / "frame_0001.png", hw)
    assert convert("sintel", src, tmp_path / "sintel.npz") == 1
    t = load_targets(tmp_path / "sintel.npz")
    assert np.array_equal(t.depth[0], d) and t.K[0, 0, 0] == 688 and t.K[0, 1, 2] == 217.5
    assert t.images[0].endswith("training/final/alley_1/frame_0001.png")
    with pytest.raises(MissingDataset, match="image not found"):
        convert("sintel", src, tmp_path / "clean.npz", **{"pass": "clean"})
    (src / "training" / "depth" / "alley_1" / "frame_0001.dpt").write_bytes(b"\0" * 20)
    with pytest.raises(ValueError, match="bad tag"):
        convert("sintel", src, tmp_path / "bad.npz")


def _nyud_arrays(n=3, hw=(48, 64)):
    rng = np.random.default_rng(5)
    return rng.integers(0, 255, (*hw, 3, n), dtype=np.uint8), rng.uniform(0.5, 9, (*hw, n)).astype(np.float32)


def test_nyud_v5_mat(tmp_path):
    from scipy.io import savemat

    images, depths = _nyud_arrays()
    savemat(tmp_path / "nyu_depth_v2_labeled.mat", {"images": images, "depths": depths})
    savemat(tmp_path / "splits.mat", {"testNdxs": np.array([[3], [1]]), "trainNdxs": np.array([[2]])})
    assert convert("nyud", tmp_path, tmp_path / "out" / "nyud.npz", protocol="corrected") == 2
    t = load_targets(tmp_path / "out" / "nyud.npz")
    assert np.allclose(t.depth[0], depths[..., 2]) and np.allclose(t.depth[1], depths[..., 0])
    assert np.array_equal(np.asarray(Image.open(t.images[0])), images[..., 2])
    assert t.dataset == "nyud" and t.cloud is False and t.K[0, 0, 0] == pytest.approx(518.8579)
    # kbr: the authors' export_nyud.py decrements twice: testNdx 3 -> frame 1, testNdx 1 -> frame -1 (the last)
    assert convert("nyud", tmp_path, tmp_path / "kbr" / "nyud.npz") == 2
    k = load_targets(tmp_path / "kbr" / "nyud.npz")
    assert np.allclose(k.depth[0], depths[..., 1]) and np.allclose(k.depth[1], depths[..., 2])
    assert np.array_equal(np.asarray(Image.open(k.images[1])), images[..., 2]) and k.protocol == "kbr"


def test_nyud_v73_hdf5(tmp_path):
    h5py = pytest.importorskip("h5py")
    images, depths = _nyud_arrays()
    # MATLAB v7.3: a 512-byte user block, then HDF5 with the dimensions reversed
    with h5py.File(tmp_path / "nyu_depth_v2_labeled.mat", "w", userblock_size=512) as f:
        f["images"] = images.transpose(3, 2, 1, 0)
        f["depths"] = depths.transpose(2, 1, 0)
    with h5py.File(tmp_path / "splits.mat", "w", userblock_size=512) as f:
        f["testNdxs"] = np.array([[2.0, 3.0, 1.0]])
    mat = tmp_path / "nyu_depth_v2_labeled.mat"
    assert convert("nyud", mat, tmp_path / "nyud.npz", protocol="corrected") == 3
    t = load_targets(tmp_path / "nyud.npz")
    assert np.allclose(t.depth[0], depths[..., 1]) and np.allclose(t.depth[1], depths[..., 2])
    assert np.array_equal(np.asarray(Image.open(t.images[1])), images[..., 2])
    assert convert("nyud", mat, tmp_path / "kbr.npz") == 3
    k = load_targets(tmp_path / "kbr.npz")  # frames 0, 1 and (testNdx 1) the last, 2
    assert [np.allclose(k.depth[i], depths[..., f]) for i, f in enumerate((0, 1, 2))] == [True] * 3


def test_tum_associates_timestamps(tmp_path):
    seq = tmp_path / "tum" / "rgbd_dataset_freiburg1_xyz"
    hw = (12, 16)
    rgb, dep = ["# color images", "# file: 'rgbd_dataset_freiburg1_xyz.bag'", "# timestamp filename"], ["# depth"]
    truth = {}
    for i, (tr, td) in enumerate(((100.000, 100.010), (100.100, 100.105), (100.200, 100.260))):
        write_rgb(seq / "rgb" / f"{tr:.6f}.png", hw, seed=i)
        d = depth_map(hw, seed=i, hi=5)
        write_png16(seq / "depth" / f"{td:.6f}.png", d, 5000)
        rgb.append(f"{tr:.6f} rgb/{tr:.6f}.png")
        dep.append(f"{td:.6f} depth/{td:.6f}.png")
        truth[i] = np.round(d * 5000) / 5000
    (seq / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (seq / "depth.txt").write_text("\n".join(dep) + "\n")
    assert convert("tum", tmp_path / "tum", tmp_path / "tum.npz") == 2  # the third pair is 60 ms apart
    t = load_targets(tmp_path / "tum.npz")
    assert np.allclose(t.depth[1], truth[1], atol=1e-6) and t.K[0, 0, 0] == pytest.approx(517.3)
    assert t.images[0].endswith("rgb/100.000000.png") and t.cloud is False


def test_mannequin(tmp_path):
    seq = tmp_path / "mc" / "test" / "00c4a2d23c90fbc9"
    seq.mkdir(parents=True)
    frame = "0 47 0 63\n50.0 50.0 32.0 24.0\n1 0 0\n0 1 0\n0 0 1\n0 0 0\n"
    (seq / "calibration.txt").write_text("2 12\n" + frame * 2)
    for stem in ("00012", "00013"):
        Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(seq / f"{stem}.jpg")
    np.save(seq / "00012.npy", depth_map((24, 32)))
    np.save(seq / "00013.npy", depth_map((12, 32)))
    # no split file: KBR's 1000-frame subset is missing, so it stops instead of scoring every frame
    with pytest.raises(MissingDataset, match="split file not found.*test_files.txt.*all_frames=1"):
        convert("mannequin", tmp_path / "mc", tmp_path / "mc.npz")
    assert convert("mannequin", tmp_path / "mc", tmp_path / "all.npz", all_frames=1, protocol="corrected") == 2
    (tmp_path / "mc" / "splits").mkdir()
    (tmp_path / "mc" / "splits" / "test_files.txt").write_text("00c4a2d23c90fbc9 00012\n00c4a2d23c90fbc9 00013\n")
    # corrected: K at the calibrated size, 48x64 (y1 - y0 + 1, x1 - x0 + 1)
    assert convert("mannequin", tmp_path / "mc", tmp_path / "mc.npz", protocol="corrected") == 2
    t = load_targets(tmp_path / "mc.npz")
    assert t.K[0, 0, 0] == 25 and t.K[0, 1, 2] == 12 and t.K[1, 1, 1] == 12.5
    assert t.shape.tolist() == [[24, 32], [12, 32]]
    # kbr: K taken as calibrated at 1080x1920, the authors' MannequinDataset.SHAPE
    convert("mannequin", tmp_path / "mc", tmp_path / "kbr.npz")
    k = load_targets(tmp_path / "kbr.npz")
    assert k.K[0, 0, 0] == pytest.approx(50 * 32 / 1920) and k.K[0, 1, 1] == pytest.approx(50 * 24 / 1080)
    assert k.K[1, 1, 2] == pytest.approx(24 * 12 / 1080) and k.protocol == "kbr"


@pytest.mark.parametrize("name", sorted(CONVERTERS))
def test_missing_dataset_is_a_clear_error(tmp_path, name):
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingDataset):
        convert(name, tmp_path / "empty", tmp_path / "out.npz")
    with pytest.raises(MissingDataset, match="source not found"):
        convert(name, tmp_path / "nowhere", tmp_path / "out.npz")


def test_unknown_dataset():
    with pytest.raises(ValueError, match="unknown dataset"):
        convert("kitti_raw", ".", "x.npz")
