"""Bad inputs end in one line naming the file and exit 2, never a traceback; nothing scored is an error."""

import numpy as np
import pytest
from typer.testing import CliRunner

from kbr.cli import app
from kbr.eval.predict import save_preds
from kbr.eval.targets import save_targets


def kbr(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def one_line_error(code, out, *needles):
    assert code == 2, out
    lines = [ln for ln in out.strip().splitlines() if not ln.startswith("score: ")]  # progress lines
    assert "Traceback" not in out and len(lines) == 1 and lines[0].startswith("error: "), out
    for n in needles:
        assert str(n) in out, out


@pytest.fixture()
def targets(tmp_path, scene):
    _, depth, K = scene
    return save_targets(tmp_path / "scene.npz", depth, K, cloud=False)


def test_all_nan_predictions_are_an_error(tmp_path, targets, scene):
    preds = save_preds(tmp_path / "nan.npz", np.full((4, 24, 48), np.nan, np.float32))
    code, out = kbr("eval", "score", preds, targets, "--out", tmp_path / "m.json")
    one_line_error(code, out, preds, "no image could be scored", "4 of 4 predictions are entirely NaN/inf")
    assert not (tmp_path / "m.json").exists()
    # one valid image is enough: the others are skipped with a warning
    pred = np.full((4, 24, 48), np.nan, np.float32)
    pred[2] = 1.0 / scene[1][2, ::2, ::2]
    code, out = kbr("eval", "score", save_preds(tmp_path / "one.npz", pred), targets, "--out", tmp_path / "m.json")
    assert code == 0 and "1/4 images" in out and "3 of 4 images skipped" in out


@pytest.mark.parametrize("content", [b"garbage" * 20, None, "npy"])
def test_a_garbage_predictions_file_is_named(tmp_path, targets, content):
    bad = tmp_path / "bad.npz"
    if content is None:
        np.savez(bad, pred=np.array([{"a": 1}], dtype=object))  # pickled objects are refused
    elif content == "npy":
        with open(bad, "wb") as f:
            np.save(f, np.zeros((4, 2, 2)))
    else:
        bad.write_bytes(content)
    one_line_error(*kbr("eval", "score", bad, targets), bad)
    one_line_error(*kbr("eval", "score", save_preds(tmp_path / "ok.npz", np.ones((4, 2, 2))), bad), bad)


def test_a_corrupt_nyud_mat_is_named(tmp_path):
    mat = tmp_path / "nyu_depth_v2_labeled.mat"
    mat.write_bytes(b"MATLAB 5.0 MAT-file" + b"\x00" * 200)
    splits = tmp_path / "splits.mat"
    splits.write_bytes(b"\x01\x02 not a mat file")
    one_line_error(*kbr("eval", "convert", "nyud", mat, "--out", tmp_path / "n.npz"), splits,
                   "not a readable NYUD-v2 MATLAB file")
    from scipy.io import savemat

    savemat(splits, {"testNdxs": np.array([[3], [4]])})
    one_line_error(*kbr("eval", "convert", "nyud", mat, "--out", tmp_path / "n.npz"), mat,
                   "not a readable NYUD-v2 MATLAB file")


def test_a_ddad_json_error_is_named(tmp_path):
    root = tmp_path / "ddad" / "ddad_train_val"
    root.mkdir(parents=True)
    (root / "ddad.json").write_text('{"scene_splits": {"1": {"filenames": ["000150/scene_abc.json"]}}}')
    scene = root / "000150" / "scene_abc.json"
    scene.parent.mkdir()
    scene.write_text('{"samples": [}')
    one_line_error(*kbr("eval", "convert", "ddad", tmp_path / "ddad", "--out", tmp_path / "d.npz"), scene,
                   "not valid JSON")


def test_a_corrupt_depth_npy_is_named(tmp_path):
    scan = tmp_path / "diode" / "val" / "indoors" / "scene_00019" / "scan_00183"
    scan.mkdir(parents=True)
    from tests.helpers import write_rgb

    write_rgb(scan / "00019_00183_indoors_000_010.png", (4, 4))
    np.save(scan / "00019_00183_indoors_000_010_depth_mask.npy", np.ones((4, 4)))
    bad = scan / "00019_00183_indoors_000_010_depth.npy"
    bad.write_bytes(b"\x93NUMPY broken")
    one_line_error(*kbr("eval", "convert", "diode_indoors", tmp_path / "diode", "--out", tmp_path / "x.npz"), bad)


@pytest.fixture()
def corrupt_model(tmp_path, tiny_model):
    """The tiny TorchScript model with its pickled module replaced by garbage: a zip that looks like TorchScript."""
    import zipfile

    bad = tmp_path / "corrupt.pt"
    with zipfile.ZipFile(tiny_model) as z, zipfile.ZipFile(bad, "w") as out:
        for info in z.infolist():
            out.writestr(info, b"garbage(((" if info.filename.endswith("/data.pkl") else z.read(info))
    return bad


def test_a_corrupt_torchscript_model_is_named(tmp_path, corrupt_model, scene_dir, scene):
    one_line_error(*kbr("eval", "predict", corrupt_model, scene_dir[0], "--out", tmp_path / "p.npz"), corrupt_model,
                   "a corrupt torchscript model")
    _, depth, K = scene
    save_targets(tmp_path / "t" / "a.npz", depth, K, images=scene_dir[1], cloud=False)
    save_targets(tmp_path / "t" / "b.npz", depth, K, images=scene_dir[1], cloud=False)
    code, out = kbr("eval", "suite", corrupt_model, tmp_path / "t", "--out", tmp_path / "res")
    one_line_error(code, out, corrupt_model, "a corrupt torchscript model")  # once, not once per dataset


def test_a_suite_where_every_dataset_fails_is_an_error(tmp_path, tiny_model, scene):
    _, depth, K = scene
    for name in ("a", "b"):
        save_targets(tmp_path / "t" / f"{name}.npz", depth, K, cloud=False)  # no images to predict on
    code, out = kbr("eval", "suite", tiny_model, tmp_path / "t", "--out", tmp_path / "res")
    assert code == 2 and "Traceback" not in out, out
    assert out.count("skipped ") == 2 and "holds no 'images'" in out
    assert f"error: {tmp_path / 't'}: no dataset could be scored (2 of 2 skipped); no metrics JSON written" in out
    assert not list(tmp_path.glob("res/*.json"))


def test_an_empty_velodyne_scan_is_named(tmp_path):
    from tests.eval.test_kitti import DATE, DRIVE, FRAME, write_raw

    src = tmp_path / "kitti_raw"
    write_raw(src)
    scan = src / DATE / DRIVE / "velodyne_points" / "data" / f"{FRAME:010d}.bin"
    scan.write_bytes(b"")
    one_line_error(*kbr("eval", "convert", "kitti_eigen", src, "--out", tmp_path / "x.npz"), scan, "empty")
    write_raw(src, points=[(6, 6, -4.0)])  # one point, behind the velodyne: nothing lands in the image
    one_line_error(*kbr("eval", "convert", "kitti_eigen", src, "--out", tmp_path / "x.npz"), scan, "no valid depth")
    assert not (tmp_path / "x.npz").exists()


def _syns(tmp_path, depth):
    from tests.helpers import write_rgb

    src = tmp_path / "syns"
    (src / "splits").mkdir(parents=True)
    (src / "splits" / "val_files.txt").write_text("01 00.png\n")
    write_rgb(src / "01" / "images" / "00.png", (6, 8))
    (src / "01" / "depths").mkdir(parents=True)
    npy = src / "01" / "depths" / "00.npy"
    if isinstance(depth, bytes):
        npy.write_bytes(depth)
    else:
        np.save(npy, depth)
    return src, npy


def test_an_all_nan_syns_depth_is_named(tmp_path):
    src, npy = _syns(tmp_path, np.full((6, 8), np.nan, np.float32))
    one_line_error(*kbr("eval", "convert", "syns_val", src, "--out", tmp_path / "x.npz"), npy, "no valid depth")
    assert not (tmp_path / "x.npz").exists()


def test_a_text_file_named_npy_is_named_for_what_it_is(tmp_path):
    src, npy = _syns(tmp_path, b"1.0 2.0 3.0\n4.0 5.0 6.0\n")
    code, out = kbr("eval", "convert", "syns_val", src, "--out", tmp_path / "x.npz")
    one_line_error(code, out, npy, "not a NumPy file (no .npy or .npz header")
    assert "pickled" not in out


def test_an_rgb_ground_truth_png_is_named(tmp_path):
    from PIL import Image

    from tests.eval.test_kitti import DRIVE, FRAME, write_raw

    src = tmp_path / "kitti_raw"
    split = write_raw(src)
    png = src / "train" / DRIVE / "proj_depth" / "groundtruth" / "image_02" / f"{FRAME:010d}.png"
    png.parent.mkdir(parents=True)
    Image.fromarray(np.full((20, 40, 3), 90, np.uint8)).save(png)
    code, out = kbr("eval", "convert", "kitti_eigen_benchmark", src, "--split", split, "--out", tmp_path / "b.npz")
    one_line_error(code, out, png, "3-channel (colour) PNG, not a depth map")
    assert "broadcast" not in out


def test_a_non_utf8_results_yaml_is_named(tmp_path):
    yaml = tmp_path / "base" / "0" / "results" / "nyud_last_lsqr.yaml"
    yaml.parent.mkdir(parents=True)
    yaml.write_bytes("AbsRel: 11.5\nnote: caf\xe9\n".encode("latin-1"))
    code, out = kbr("eval", "table", tmp_path / "base", "--ref", "base", "--out", tmp_path / "tables")
    one_line_error(code, out, yaml, "not UTF-8 text (byte 0xe9")


def test_an_all_zero_K_is_named(tmp_path, scene, scene_dir):
    _, depth, K = scene
    targets = tmp_path / "zero.npz"
    save_targets(targets, depth, K, images=scene_dir[1])
    with np.load(targets) as z:
        np.savez(targets, **{**dict(z), "K": np.zeros_like(z["K"])})
    preds = save_preds(tmp_path / "p.npz", 1.0 / depth)
    one_line_error(*kbr("eval", "score", preds, targets, "--out", tmp_path / "m.json"), targets,
                   "field 'K' of item 0 has focal lengths fx=0, fy=0: they must be positive and finite (4 of 4")
    with pytest.raises(ValueError, match="field 'K' of item 0"):
        save_targets(tmp_path / "x.npz", depth, np.zeros_like(K))
