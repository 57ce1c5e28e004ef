import numpy as np
import pytest

from kbr.eval.geometry import backproject, crop_mask, eigen_crop, intrinsics, nyud_crop, pad_K, resize_K, to_inv


def test_pad_K_shapes():
    K3 = np.array([[100, 0, 50], [0, 90, 40], [0, 0, 1]])
    K = pad_K(K3)
    assert K.shape == (4, 4) and K.dtype == np.float32 and K[3, 3] == 1 and K[:3, 3].sum() == 0
    assert pad_K(np.stack([K3, K3])).shape == (2, 4, 4)
    assert np.array_equal(pad_K(K), K)
    with pytest.raises(ValueError, match="K must be"):
        pad_K(np.eye(2))


def test_resize_K_scales_rows():
    K = resize_K(intrinsics(100, 90, 50, 40), (100, 200), (50, 400))
    assert np.allclose(K[:3, :3], [[200, 0, 100], [0, 45, 20], [0, 0, 1]])


def test_to_inv_maps_invalid_to_zero():
    assert np.array_equal(to_inv(np.array([2.0, 0.0, -1.0, 0.5])), np.array([0.5, 0, 0, 2], dtype=np.float32))


def test_backproject_reprojects():
    K = intrinsics(50, 60, 16, 12)
    depth = np.random.default_rng(0).uniform(1, 5, (24, 32))
    pts = backproject(depth, K)
    assert pts.shape == (24 * 32, 3)
    uvw = pts @ K[:3, :3].T.astype(np.float64)
    v, u = np.indices(depth.shape)
    assert np.allclose(uvw[:, 0] / uvw[:, 2], u.ravel()) and np.allclose(uvw[:, 1] / uvw[:, 2], v.ravel())
    assert np.allclose(pts[:, 2], depth.ravel())
    mask = depth > 3
    assert backproject(depth, K, mask).shape == (mask.sum(), 3)
    with pytest.raises(ValueError, match="mask"):
        backproject(depth, K, mask[:2])
    with pytest.raises(ValueError, match="depth must be"):
        backproject(depth[None], K)


def test_crops():
    m = eigen_crop(375, 1242)
    rows, cols = np.where(m.any(1))[0], np.where(m.any(0))[0]
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)
    n = nyud_crop(480, 640)
    rows, cols = np.where(n.any(1))[0], np.where(n.any(0))[0]
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (45, 471, 41, 601)
    assert crop_mask("none", 4, 4) is None
    # The two crops are different things (the public KBR code swapped them).
    assert not np.array_equal(crop_mask("eigen", 480, 640), crop_mask("nyud", 480, 640))
    with pytest.raises(ValueError, match="unknown crop"):
        crop_mask("garg", 4, 4)
