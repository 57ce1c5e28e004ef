import numpy as np
import pytest

from kbr.eval.geometry import intrinsics
from kbr.eval.targets import DATASETS, Targets, default_size, load_targets, save_targets, stack_padded, validate


def test_roundtrip_with_relative_image_paths(tmp_path, scene):
    _, depth, K = scene
    imgs = [tmp_path / "img" / f"{i}.png" for i in range(len(depth))]
    p = save_targets(tmp_path / "t.npz", depth, K[:, :3, :3], images=imgs, dataset="sintel")
    with np.load(p) as z:
        assert z["images"][0] == "img/0.png" and bool(z["cloud"])
    t = load_targets(p)
    assert t.depth.shape == depth.shape and t.K.shape == (len(depth), 4, 4) and t.dataset == "sintel"
    assert t.images[0] == str(tmp_path / "img" / "0.png") and t.spec is DATASETS["sintel"]
    assert not (tmp_path / "t.npz.tmp.npz").exists()


def test_mixed_sizes_are_padded_and_cropped_back(tmp_path):
    a, b = np.full((4, 6), 2.0, np.float32), np.full((5, 3), 3.0, np.float32)
    K = np.stack([intrinsics(1, 1, 0, 0)] * 2)
    t = load_targets(save_targets(tmp_path / "t.npz", [a, b], K, dataset="tum"))
    assert t.depth.shape == (2, 5, 6) and t.shape.tolist() == [[4, 6], [5, 3]] and t.cloud is False
    assert np.array_equal(t.item(1)[0], b) and t.depth[1, :, 3:].max() == 0


def test_invalid_values_become_zero(tmp_path):
    d = np.array([[[1.0, np.nan], [np.inf, -2.0]]], np.float32)
    t = load_targets(save_targets(tmp_path / "t.npz", d, intrinsics(1, 1, 0, 0)[None]))
    assert t.depth.tolist() == [[[1.0, 0.0], [0.0, 0.0]]]


def test_validation_errors(tmp_path):
    d = np.ones((2, 3, 4), np.float32)
    with pytest.raises(ValueError, match="K must be"):
        validate(Targets(d, np.ones((3, 4, 4))))
    with pytest.raises(ValueError, match="edge"):
        validate(Targets(d, np.ones((2, 4, 4)), edge=np.ones((2, 3, 3), bool)))
    with pytest.raises(ValueError, match="images"):
        validate(Targets(d, np.ones((2, 4, 4)), images=["a"]))
    with pytest.raises(FileNotFoundError):
        load_targets(tmp_path / "missing.npz")
    np.savez(tmp_path / "bad.npz", pred=d)
    with pytest.raises(ValueError, match="needs 'depth' and 'K'"):
        load_targets(tmp_path / "bad.npz")


def test_helpers():
    assert default_size(375, 1242) == (192, 640) and default_size(480, 640) == (480, 640)
    out, sizes = stack_padded([np.ones((2, 2)), np.ones((1, 3))])
    assert out.shape == (2, 2, 3) and sizes.tolist() == [[2, 2], [1, 3]]
    assert DATASETS["kitti_eigen_benchmark"].size == (192, 640) and DATASETS["nyud"].crop == "nyud"
    assert DATASETS["ddad"].size == (416, 640) == default_size(1216, 1936)  # the authors' size and our rule agree
    assert DATASETS["nyud"].crop_for("kbr") == "eigen" and DATASETS["nyud"].crop_for("corrected") == "nyud"
    assert "syns_patches" not in DATASETS and DATASETS["syns_val"].edges and DATASETS["syns_test"].edges


def test_K_3x3_and_shared_K_are_promoted(tmp_path, scene):
    _, depth, K = scene
    n = len(depth)
    for name, stored in (("n33", K[:, :3, :3]), ("one33", K[0, :3, :3]), ("one44", K[0])):
        np.savez(tmp_path / f"{name}.npz", depth=depth, K=stored)
        t = load_targets(tmp_path / f"{name}.npz")
        assert t.K.shape == (n, 4, 4) and t.K.dtype == np.float32
        expected = K if name == "n33" else np.broadcast_to(K[0], (n, 4, 4))
        assert np.array_equal(t.K, expected)  # K[:, 3, 3] = 1, the rest zero-padded
    t = load_targets(save_targets(tmp_path / "saved.npz", depth, K[0, :3, :3]))  # save_targets takes one K too
    assert np.array_equal(t.K, np.broadcast_to(K[0], (n, 4, 4)))


def test_K_of_another_shape_is_a_one_line_error(tmp_path, scene):
    _, depth, K = scene
    for i, bad in enumerate((K[:, :3, :4], K[:2], K[:, :3, :3].reshape(-1, 9), np.ones(3))):
        path = tmp_path / f"bad{i}.npz"
        np.savez(path, depth=depth, K=bad)
        with pytest.raises(ValueError) as e:
            load_targets(path)
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"{path}: field 'K'") and str(bad.shape) in msg
