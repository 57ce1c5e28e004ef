"""Your own RGB-D folder (``kbr eval convert rgbd``) and the labelled panels that show ground truth and error."""

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from kbr.eval.datasets import convert
from kbr.eval.targets import load_targets
from tests.helpers import write_png16, write_rgb

HW = (12, 16)


def kbr_cli(*args):
    from kbr.cli import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def ramp(hw=HW, lo=1.0, hi=9.0):
    return np.linspace(lo, hi, hw[0] * hw[1], dtype=np.float32).reshape(hw)


@pytest.fixture()
def folder(tmp_path):
    """rgb/ with a sub-folder, depth/ as .npy (metres) and 16-bit .png (mm), one mask, folder and per-image K."""
    src = tmp_path / "mine"
    write_rgb(src / "rgb" / "a.jpg", HW)
    write_rgb(src / "rgb" / "seq" / "b.png", HW, seed=1)
    write_rgb(src / "rgb" / "seq" / "c.png", (24, 32), seed=2)  # depth at half the image's size
    (src / "depth" / "seq").mkdir(parents=True)
    np.save(src / "depth" / "a.npy", 1000 * ramp()[..., None])  # mm; (H, W, 1) is read as (H, W)
    write_png16(src / "depth" / "seq" / "b.png", ramp(), 1000.0)
    np.save(src / "depth" / "seq" / "c.npy", 1000 * ramp())
    mask = np.ones(HW, np.uint8) * 255
    mask[:, :4] = 0
    (src / "mask" / "seq").mkdir(parents=True)
    Image.fromarray(mask).save(src / "mask" / "seq" / "b.png")
    (src / "intrinsics.txt").write_text("# fx fy cx cy\n20 21 8 6\n")  # every image below SRC
    (src / "rgb" / "seq" / "intrinsics.txt").write_text("30 0 7.5\n0 31 5.5\n0 0 1\n")  # seq/ (a 3x3 K)
    (src / "intrinsics" / "seq").mkdir(parents=True)
    (src / "intrinsics" / "seq" / "c.json").write_text(json.dumps({"fx": 40, "fy": 42, "cx": 16, "cy": 12}))
    return src


def test_a_folder_of_images_and_depth_maps(folder, tmp_path):
    code, out = kbr_cli("eval", "convert", "rgbd", folder, "--out", tmp_path / "t.npz", "--opt", "depth_scale=1000",
                        "--opt", "max_depth=8.5", "--opt", "dataset=my_room")
    assert code == 0, out
    t = load_targets(tmp_path / "t.npz")
    assert len(t) == 3 and t.dataset == "my_room" and t.cloud and t.protocol == "kbr"
    assert [p.split("/")[-1] for p in t.images] == ["a.jpg", "b.png", "c.png"]
    a, b, c = (t.item(i)[0] for i in range(3))
    r = ramp()
    # stored value / depth_scale, .npy and 16-bit PNG alike; at or above max_depth invalid; the mask's zeros
    assert np.allclose(a, np.where(r < 8.5, r, 0)) and (a > 0).sum() == (r < 8.5).sum() > 100
    assert np.allclose(b[:, 4:], np.where(r < 8.5, np.round(r * 1000) / 1000, 0)[:, 4:], atol=1e-6)
    assert (b[:, :4] == 0).all() and b[-1, -1] == 0 and c.shape == HW
    # K: the folder file (SRC), the nearer folder's 3x3, the per-image JSON rescaled to the half-size depth map
    assert t.K[0, 0, 0] == 20 and t.K[0, 1, 1] == 21 and t.K[0, 0, 2] == 8
    assert t.K[1, 0, 0] == 30 and t.K[1, 1, 2] == pytest.approx(5.5)
    assert t.K[2, 0, 0] == pytest.approx(20) and t.K[2, 1, 1] == pytest.approx(21) and t.K[2, 0, 2] == 8


def test_without_intrinsics_the_camera_is_nominal_and_clouds_are_off(folder, tmp_path):
    for f in (folder / "intrinsics.txt", folder / "rgb" / "seq" / "intrinsics.txt",
              folder / "intrinsics" / "seq" / "c.json"):
        f.unlink()
    convert("rgbd", folder, tmp_path / "t.npz", depth_scale=1000, min_depth="1.01")
    t = load_targets(tmp_path / "t.npz")
    assert not t.cloud and t.dataset == "rgbd" and t.K[0, 0, 0] == 16 and t.K[0, 0, 2] == 8
    assert t.item(0)[0][0, 0] == 0 and t.item(0)[0][0, 1] > 1.01  # 1 m is below min_depth


@pytest.mark.parametrize("fault", ["png_without_scale", "rgb_png", "no_depth", "orphan_depth", "bad_K", "mask_size",
                                   "text_npy", "some_K", "all_invalid", "no_image"])
def test_a_bad_item_is_one_line_naming_its_file(folder, tmp_path, fault):
    opts = ["--opt", "depth_scale=1000"]
    if fault == "png_without_scale":
        opts, bad = [], folder / "depth" / "seq" / "b.png"
    elif fault == "rgb_png":  # a colourised depth image
        bad = folder / "depth" / "seq" / "b.png"
        write_rgb(bad, HW)
    elif fault == "no_depth":
        (folder / "depth" / "a.npy").unlink()
        bad = folder / "rgb" / "a.jpg"
    elif fault == "orphan_depth":
        bad = folder / "depth" / "d.npy"
        np.save(bad, ramp())
    elif fault == "bad_K":
        bad = folder / "intrinsics.txt"
        bad.write_text("20 21 8\n")
    elif fault == "mask_size":
        bad = folder / "mask" / "seq" / "b.png"
        Image.fromarray(np.ones((5, 5), np.uint8)).save(bad)
    elif fault == "text_npy":
        bad = folder / "depth" / "a.npy"
        bad.write_text("not an array")
    elif fault == "some_K":
        (folder / "intrinsics.txt").unlink()
        bad = folder / "rgb" / "a.jpg"
    elif fault == "all_invalid":
        bad = folder / "depth" / "a.npy"
        np.save(bad, np.zeros(HW, np.float32))
    else:  # an image file that is not one
        bad = folder / "rgb" / "a.jpg"
        bad.write_bytes(b"garbage")
    code, out = kbr_cli("eval", "convert", "rgbd", folder, "--out", tmp_path / "t.npz", *opts)
    assert code == 2 and len(out.strip().splitlines()) == 1 and "Traceback" not in out, out
    assert str(bad) in out and out.startswith("error: rgbd: "), out
    assert not (tmp_path / "t.npz").exists()


def test_exr_depth(folder, tmp_path, monkeypatch):
    import sys

    from kbr.eval.datasets.rgbd import read_depth

    monkeypatch.setitem(sys.modules, "OpenEXR", None)  # the reader not installed: say what to do, naming the file
    with pytest.raises(ValueError, match=r"x\.exr: reading .exr needs the OpenEXR package"):
        read_depth(tmp_path / "x.exr", None)
    monkeypatch.undo()
    OpenEXR = pytest.importorskip("OpenEXR")
    (folder / "depth" / "a.npy").unlink()
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"Z": ramp()}) as f:
        f.write(str(folder / "depth" / "a.exr"))
    convert("rgbd", folder, tmp_path / "t.npz", depth_scale=1)
    assert np.allclose(load_targets(tmp_path / "t.npz").item(0)[0], ramp())


def test_panels_show_ground_truth_and_error_with_labels(tmp_path, scene):
    from kbr.eval.panel import GREY, LABEL_H, write_panels
    from kbr.eval.targets import Targets
    from kbr.eval.viz import colourise

    images, depth, K = scene
    h, w = depth.shape[1:]
    gt = depth.copy()
    gt[:, :5] = 0  # no ground truth in the top rows
    pred = (1 / depth)[:, ::2, ::2] * 3.0 + 0.01  # half size, off by a scale and shift in disparity
    out = write_panels(tmp_path / "v", images, pred, depths=Targets(gt, K))
    panel = np.asarray(Image.open(out[0]))
    # labelled columns: input | prediction | ground truth | bar | error | bar
    assert panel.shape == (LABEL_H + h, 4 * w + 2 * 64, 3)
    assert (panel[:LABEL_H, :w] < 128).any()  # a label is drawn above the input
    body = panel[LABEL_H:]
    gt_disp = np.where(gt[0] > 0, 1 / np.maximum(gt[0], 1e-6), 0)
    from kbr.eval.viz import disparity_range

    lo, hi = disparity_range(gt_disp)
    assert np.array_equal(body[:, 2 * w:3 * w], colourise(gt_disp, vmin=lo, vmax=hi))  # ground truth, 1/m
    assert (body[:5, 3 * w + 64:4 * w + 64] == GREY).all()  # the error where there is no ground truth
    # the prediction is drawn aligned: nearly the ground truth's colours where it is valid
    assert np.abs(body[5:, w:2 * w].astype(int) - body[5:, 2 * w:3 * w].astype(int)).mean() < 12
    # targets of a known dataset: its crop, as scoring applies it (KITTI Eigen: the Garg crop), greys the rest
    kitti = np.asarray(Image.open(write_panels(tmp_path / "k", images[:1], pred[:1],
                                               depths=Targets(depth[:1], K[:1], dataset="kitti_eigen"))[0]))[LABEL_H:]
    assert (kitti[: int(0.4 * h), 3 * w + 64:4 * w + 64] == GREY).all()
    assert not (kitti[int(0.6 * h), 3 * w + 64 + w // 2] == GREY).all()
    # without ground truth: input | prediction | bar, labelled
    plain = np.asarray(Image.open(write_panels(tmp_path / "p", images[:1], pred[:1])[0]))
    assert plain.shape == (LABEL_H + h, 2 * w + 64, 3)


def test_the_demo_panel_has_the_error_column(tmp_path, scene):
    from kbr.eval.demo_trained import panel

    images, depth, _ = scene
    paths = []
    for i, img in enumerate(images):
        paths.append(tmp_path / f"{i}.png")
        Image.fromarray(img).save(paths[-1])
    out = panel(tmp_path / "panel.png", paths, depth, 1 / depth, n=2)
    h, w = depth.shape[1:]
    assert Image.open(out).size == (4 * w + 2 * 64, 2 * (h + 16))


def test_convert_predict_score_on_your_own_folder(folder, tmp_path, tiny_model):
    convert("rgbd", folder, tmp_path / "t.npz", depth_scale=1000)
    code, out = kbr_cli("eval", "predict", tiny_model, tmp_path / "t.npz", "--out", tmp_path / "p.npz", "--device",
                        "cpu")
    assert code == 0, out
    code, out = kbr_cli("eval", "score", tmp_path / "p.npz", tmp_path / "t.npz", "--out", tmp_path / "m.json")
    assert code == 0 and "rgbd [lsqr, kbr] 3/3 images" in out, out
    assert "f_score_10" in json.loads((tmp_path / "m.json").read_text())["metrics"]  # real K: point clouds
