import numpy as np
import pytest
import torch

from train.augment import (
    AR_RATIOS,
    FILL_MODES,
    RANDAUG_OPS,
    AugConfig,
    ar_crop_box,
    ar_target_size,
    aspect_ratio_aug,
    color_jitter,
    crop_resize,
    cutout,
    photometric,
    randaug_op,
)


def test_ratios_are_the_papers_16():
    assert len(AR_RATIOS) == 16 and len(set(AR_RATIOS)) == 16
    assert sum(w < h for w, h in AR_RATIOS) == 5 and (1, 1) in AR_RATIOS  # portrait: 5 ratios and 1:1


@pytest.mark.parametrize("ratio", [w / h for w, h in AR_RATIOS])
def test_target_size_multiple_of_32_about_base_pixels(ratio):
    h, w = ar_target_size(ratio, (384, 640))
    assert h % 32 == 0 and w % 32 == 0
    assert 0.75 < h * w / (384 * 640) < 1.3
    assert abs(np.log(w / h / ratio)) < 0.2


def test_crop_box_inside_and_ratio():
    for ratio in (6 / 13, 1.0, 18 / 5):
        for scale in (0.5, 1.0):
            y0, x0, h, w = ar_crop_box(384, 640, ratio, scale)
            assert 0 <= y0 and 0 <= x0 and y0 + h <= 384 and x0 + w <= 640
            assert abs(w / h - ratio) / ratio < 0.02
            assert max(h / 384, w / 640) == pytest.approx(scale, abs=0.01)
    with pytest.raises(ValueError):
        ar_crop_box(10, 10, 1.0, 1.5)


def test_araug_keeps_K_consistent():
    """Project a 3-D point before and after crop + resize: it lands where the image content moved."""
    K = torch.tensor([[[300.0, 0, 319.5], [0, 310.0, 191.5], [0, 0, 1]]], dtype=torch.float64)
    X = torch.tensor([0.4, -0.3, 3.0], dtype=torch.float64)
    u = (K[0] @ X)[:2] / X[2]
    box, size = (40, 100, 300, 400), (256, 320)
    _, K2 = crop_resize(torch.zeros(1, 1, 3, 384, 640, dtype=torch.float64), K, box, size)
    u2 = (K2[0] @ X)[:2] / X[2]
    y0, x0, h, w = box
    expect = (u - torch.tensor([x0, y0]) + 0.5) * torch.tensor([size[1] / w, size[0] / h]) - 0.5
    torch.testing.assert_close(u2, expect.double())


def test_araug_image_content_follows_K():
    # A bright dot at the projection of X must stay at the projection of X under the new K.
    K = torch.tensor([[[40.0, 0, 47.5], [0, 40.0, 31.5], [0, 0, 1]]])
    X = torch.tensor([0.325, 0.225, 2.0])  # projects onto pixel centre (54, 36)
    u = ((K[0] @ X)[:2] / X[2]).round().long()
    img = torch.zeros(1, 1, 3, 64, 96)
    img[..., u[1] - 2:u[1] + 3, u[0] - 2:u[0] + 3] = 1
    out, K2 = crop_resize(img, K, (8, 16, 48, 64), (96, 128))
    u2 = (K2[0] @ X)[:2] / X[2]
    ys, xs = torch.nonzero(out[0, 0, 0] > 0.5, as_tuple=True)
    assert abs(xs.float().mean() - u2[0]) < 0.3 and abs(ys.float().mean() - u2[1]) < 0.3


def test_aspect_ratio_aug_batch_level():
    rng = np.random.default_rng(0)
    a, b = torch.rand(2, 3, 3, 64, 96), torch.rand(2, 3, 3, 64, 96)
    K = torch.eye(3).expand(2, 3, 3).clone()
    (a2, b2), K2 = aspect_ratio_aug([a, b], K, (64, 96), rng, p=1.0)
    assert a2.shape == b2.shape and a2.shape[:3] == (2, 3, 3)
    assert a2.shape[-1] % 32 == 0 and a2.shape[-2] % 32 == 0
    (a3, _), K3 = aspect_ratio_aug([a, b], K, (64, 96), rng, p=0.0)
    assert a3 is a and K3 is K


def test_photometric_identical_on_all_views():
    v = torch.rand(1, 3, 32, 48).expand(3, 3, 32, 48).clone()
    cfg = AugConfig(jitter=1.0, randaug=1.0, cutout=1.0)
    for seed in range(5):
        out = photometric(v, cfg, np.random.default_rng(seed))
        assert out.shape == v.shape and 0 <= out.min() and out.max() <= 1
        torch.testing.assert_close(out[0], out[1])
        torch.testing.assert_close(out[0], out[2])


def test_photometric_off_is_identity_and_deterministic():
    v = torch.rand(3, 3, 16, 16)
    assert torch.equal(photometric(v, AugConfig.off(), np.random.default_rng(0)), v)
    cfg = AugConfig(jitter=1.0, randaug=1.0, cutout=1.0)
    a, b = photometric(v, cfg, np.random.default_rng(3)), photometric(v, cfg, np.random.default_rng(3))
    torch.testing.assert_close(a, b)


@pytest.mark.parametrize("op", RANDAUG_OPS)
def test_randaug_ops(op):
    x = torch.rand(2, 3, 16, 16) * 0.5 + 0.2
    y = randaug_op(x, op, 0.7)
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    if op == "identity":
        assert torch.equal(y, x)


def test_randaug_exception():
    with pytest.raises(ValueError):
        randaug_op(torch.rand(1, 3, 8, 8), "rotate", 0.5)
    with pytest.raises(ValueError):
        randaug_op(torch.rand(3, 8, 8), "identity", 0.5)


@pytest.mark.parametrize("fill", FILL_MODES)
def test_cutout_fills(fill):
    x = torch.full((2, 3, 10, 10), 0.25)
    y = cutout(x, (2, 3, 4, 5), fill, np.random.default_rng(0))
    box = y[:, :, 2:6, 3:8]
    assert torch.equal(y[:, :, :2], x[:, :, :2])
    torch.testing.assert_close(box[0], box[1])
    want = {"white": 1.0, "black": 0.0, "grey": 0.5}
    if fill in want:
        assert torch.all(box == want[fill])
    with pytest.raises(ValueError):
        cutout(x, (0, 0, 1, 1), "plaid", np.random.default_rng(0))


def test_color_jitter_neutral():
    x = torch.rand(2, 3, 8, 8)
    torch.testing.assert_close(color_jitter(x, 1.0, 1.0, 1.0, 0.0), x, atol=1e-5, rtol=0)
