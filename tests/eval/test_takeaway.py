"""Predictions a user can take away: image names and the checkpoint in the NPZ, score's model from it, and
`kbr eval predict --depth-out`: one depth file per image at the image's own size, upsampled as the authors'
quickstart (jspenmar/slowtv_monodepth api/quickstart/run.py) does."""

import hashlib
import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from kbr.cli import app
from kbr.eval.predict import load_preds, save_preds
from kbr.eval.targets import save_targets

torch = pytest.importorskip("torch")


def kbr(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def one_line_error(code, out, *needles):
    assert code == 2, out
    lines = [ln for ln in out.strip().splitlines() if not ln.startswith(("predict: ", "score: "))]  # progress
    assert "Traceback" not in out and len(lines) == 1 and lines[0].startswith("error: "), out
    for n in needles:
        assert str(n) in lines[0], out


@pytest.fixture()
def two_sizes(tmp_path, scene):
    """A folder of two images of different sizes: a.png 48x96 (landscape) and b.jpg 40x30 (portrait)."""
    folder = tmp_path / "imgs"
    folder.mkdir()
    Image.fromarray(scene[0][0]).save(folder / "a.png")
    Image.fromarray(np.ascontiguousarray(scene[0][1][:40, :30])).save(folder / "b.jpg", quality=95)
    return folder


def test_the_npz_names_each_image_and_the_checkpoint(tmp_path, tiny_model, scene, scene_dir):
    code, out = kbr("eval", "predict", tiny_model, scene_dir[0], "--out", tmp_path / "p.npz")
    assert code == 0, out
    digest = hashlib.sha256(tiny_model.read_bytes()).hexdigest()
    with np.load(tmp_path / "p.npz", allow_pickle=False) as z:
        assert z["names"].tolist() == [p.name for p in scene_dir[1]]  # relative to the input folder
        assert str(z["ckpt"]) == str(tiny_model.resolve()) and str(z["ckpt_sha256"]) == digest
        assert z["pred"].shape[0] == 4 and z["size"].tolist() == [320, 640]  # the NPZ as before
    # a targets NPZ: its images as it lists them (here absolute: they lie outside its folder)
    _, depth, K = scene
    targets = save_targets(tmp_path / "t.npz", depth, K, images=scene_dir[1], cloud=False)
    code, out = kbr("eval", "predict", tiny_model, targets, "--out", tmp_path / "q.npz", "--size", "32x64",
                    "--depth-out", tmp_path / "d")
    assert code == 0, out
    with np.load(tmp_path / "q.npz") as z:
        assert z["names"].tolist() == [str(p.resolve()) for p in scene_dir[1]] and str(z["ckpt_sha256"]) == digest
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == [f"{p.stem}.png" for p in scene_dir[1]]


def test_score_takes_the_model_from_the_npz_and_model_still_wins(tmp_path, tiny_model, scene, scene_dir):
    _, depth, K = scene
    targets = save_targets(tmp_path / "t.npz", depth, K, images=scene_dir[1], cloud=False)
    preds = tmp_path / "p.npz"
    assert kbr("eval", "predict", tiny_model, targets, "--out", preds, "--size", "32x64")[0] == 0
    code, out = kbr("eval", "score", preds, targets, "--out", tmp_path / "m.json")
    assert code == 0, out
    result = json.loads((tmp_path / "m.json").read_text())
    assert result["model"] == str(tiny_model.resolve())
    assert result["ckpt_sha256"] == hashlib.sha256(tiny_model.read_bytes()).hexdigest()
    code, out = kbr("eval", "score", preds, targets, "--out", tmp_path / "n.json", "--model", "mine")
    assert code == 0 and json.loads((tmp_path / "n.json").read_text())["model"] == "mine", out
    # an NPZ written before the fields (or by save_preds alone) still scores, with no model
    old = save_preds(tmp_path / "old.npz", load_preds(preds))
    code, out = kbr("eval", "score", old, targets, "--out", tmp_path / "o.json")
    assert code == 0, out
    assert json.loads((tmp_path / "o.json").read_text())["model"] is None


def test_depth_out_writes_each_image_at_its_own_size(tmp_path, tiny_model, two_sizes):
    code, out = kbr("eval", "predict", tiny_model, two_sizes, "--out", tmp_path / "p.npz", "--depth-out",
                    tmp_path / "d", "--depth-format", "both")
    assert code == 0 and "2 depth maps" in out, out
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["a.npy", "a.png", "b.npy", "b.png"]
    for stem, hw in (("a", (48, 96)), ("b", (40, 30))):
        with Image.open(tmp_path / "d" / f"{stem}.png") as im:
            assert im.size == hw[::-1] and np.asarray(im).dtype == np.uint16
        depth = np.load(tmp_path / "d" / f"{stem}.npy")
        assert depth.shape == hw and depth.dtype == np.float32 and (depth > 0).all()
    assert [p.shape for p in load_preds(tmp_path / "p.npz")] == [(320, 640), (384, 288)]  # network size, as before


def test_png16_decodes_to_the_depth_within_the_quantisation(tmp_path, tiny_model, two_sizes):
    code, out = kbr("eval", "predict", tiny_model, two_sizes, "--out", tmp_path / "p.npz", "--depth-out",
                    tmp_path / "d", "--depth-format", "both")
    assert code == 0, out
    for stem in ("a", "b"):
        depth = np.load(tmp_path / "d" / f"{stem}.npy")
        png = np.asarray(Image.open(tmp_path / "d" / f"{stem}.png")).astype(np.float64)
        assert np.abs(png / 256 - depth).max() <= 0.5 / 256 + 1e-6  # metres x 256, as KITTI
    # another scale, and disparity: the same rule, value = png / scale
    code, out = kbr("eval", "predict", tiny_model, two_sizes, "--out", tmp_path / "q.npz", "--depth-out",
                    tmp_path / "e", "--depth-format", "both", "--what", "disparity", "--png-scale", "1000")
    assert code == 0, out
    disp = np.load(tmp_path / "e" / "a.npy")
    png = np.asarray(Image.open(tmp_path / "e" / "a.png")).astype(np.float64)
    assert np.abs(png / 1000 - disp).max() <= 0.5 / 1000 + 1e-6
    from kbr.eval.takeaway import encode_png16

    assert encode_png16(np.array([0.0, -1.0, np.nan, np.inf, 1e-6, 1e6])).tolist() == [0, 0, 0, 0, 1, 65535]


def test_upsampling_is_the_quickstarts_on_the_npz_prediction(tmp_path, tiny_model, two_sizes):
    code, out = kbr("eval", "predict", tiny_model, two_sizes, "--out", tmp_path / "p.npz", "--depth-out",
                    tmp_path / "disp", "--depth-format", "npy", "--what", "disparity")
    assert code == 0, out
    assert kbr("eval", "predict", tiny_model, two_sizes, "--out", tmp_path / "p2.npz", "--depth-out",
               tmp_path / "depth", "--depth-format", "npy")[0] == 0
    for pred, stem, hw in zip(load_preds(tmp_path / "p.npz"), ("a", "b"), ((48, 96), (40, 30))):
        # api/quickstart/run.py main: F.interpolate(disp, size=ref_shape, mode='bilinear', align_corners=False)
        ref = torch.nn.functional.interpolate(torch.from_numpy(pred)[None, None], size=hw, mode="bilinear",
                                              align_corners=False)[0, 0].numpy()
        assert np.allclose(np.load(tmp_path / "disp" / f"{stem}.npy"), ref, rtol=0, atol=1e-6)
        assert np.allclose(np.load(tmp_path / "depth" / f"{stem}.npy"), 1 / ref, rtol=1e-5)  # disparity, then 1/x
        nearest = torch.nn.functional.interpolate(torch.from_numpy(pred)[None, None], size=hw)[0, 0].numpy()
        assert not np.allclose(ref, nearest, atol=1e-6)  # the check can tell one interpolation from another


def test_sub_folders_keep_two_images_of_one_stem_apart(tmp_path, tiny_model, scene):
    _, depth, K = scene
    paths = []
    for side, img in (("left", scene[0][0]), ("right", scene[0][1])):
        (tmp_path / side).mkdir()
        paths.append(tmp_path / side / "0000.png")
        Image.fromarray(img).save(paths[-1])
    targets = save_targets(tmp_path / "t.npz", depth[:2], K[:2], images=paths, cloud=False)
    code, out = kbr("eval", "predict", tiny_model, targets, "--out", tmp_path / "p.npz", "--size", "32x64",
                    "--depth-out", tmp_path / "d")
    assert code == 0, out
    with np.load(tmp_path / "p.npz") as z:
        assert z["names"].tolist() == ["left/0000.png", "right/0000.png"]
    a, b = (np.asarray(Image.open(tmp_path / "d" / side / "0000.png")) for side in ("left", "right"))
    assert a.shape == b.shape == (48, 96) and not np.array_equal(a, b)
    # one stem twice in one folder (a.png, a.jpg) is refused before anything is written
    Image.fromarray(scene[0][0]).save(tmp_path / "left" / "0000.jpg")
    code, out = kbr("eval", "predict", tiny_model, tmp_path / "left", "--out", tmp_path / "q.npz", "--depth-out",
                    tmp_path / "e")
    one_line_error(code, out, "0000.jpg", "0000.png", "would both write")
    assert not (tmp_path / "q.npz").exists() and not (tmp_path / "e").exists()


def test_an_existing_file_is_never_overwritten_without_force(tmp_path, tiny_model, two_sizes):
    mine = tmp_path / "d" / "b.png"
    mine.parent.mkdir()
    mine.write_bytes(b"the user's own file")
    args = ["eval", "predict", tiny_model, two_sizes, "--out", tmp_path / "p.npz", "--depth-out", tmp_path / "d"]
    code, out = kbr(*args)
    one_line_error(code, out, mine, "exists already", "--force")
    assert mine.read_bytes() == b"the user's own file"
    assert not (tmp_path / "d" / "a.png").exists() and not (tmp_path / "p.npz").exists()  # nothing written
    code, out = kbr(*args, "--force")
    assert code == 0, out
    with Image.open(mine) as im:
        assert im.size == (30, 40)
    # the options need --depth-out; a bad value is one line
    one_line_error(*kbr("eval", "predict", tiny_model, two_sizes, "--what", "depth"), "--what", "--depth-out")
    one_line_error(*kbr(*args, "--force", "--depth-format", "tiff"), "--depth-format", "png16")
