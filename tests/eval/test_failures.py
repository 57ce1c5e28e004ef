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
