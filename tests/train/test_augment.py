
import numpy as np
import pytest
import torch

from kbr.train.araug import AR_RATIOS, ar_label, ar_plan, box_intrinsics, fit_pixels, plan_box, sample_crop
from kbr.train.augment import FILL_MODES, RANDAUG_OPS, AugConfig, color_jitter, cutout, photometric, randaug_op

KBR_AR = AugConfig(araug=1.0, araug_ref=(384, 640))  # the kbr config's AR-Aug, always cropping


def test_ratios_are_the_papers_16():
    assert len(AR_RATIOS) == 16 and len(set(AR_RATIOS)) == 16
    assert sum(w < h for w, h in AR_RATIOS) == 5 and (1, 1) in AR_RATIOS  # portrait: 5 ratios and 1:1


def test_fit_pixels_is_the_authors_rule():
    # src/core/aspect_ratio.py: sample_resize. Uncropped frames at eps 1: the sizes the authors train at.
    assert fit_pixels((720, 1280), (384, 640), 1.0) == (352, 640)
    assert fit_pixels((376, 1242), (384, 640), 1.0) == (256, 864)
    assert fit_pixels((192, 640), (384, 640), 1.0) == (256, 896)  # their no_ar_aug KITTI batches
    for (h, w) in [(360, 166), (700, 1270), (200, 720), (500, 500), (360, 1296)]:
        oh, ow = fit_pixels((h, w), (384, 640), 0.8)
        assert oh % 32 == 0 and ow % 32 == 0 and oh * ow <= 0.8 * 384 * 640
        assert abs(np.log(ow / oh * h / w)) < 0.25  # about the crop's aspect
    # worked by hand: scale sqrt(245760 / 59760) = 2.028 -> 736x352 (round to 32) -> 704x320 -> 672x288 fits
    assert fit_pixels((360, 166), (384, 640), 0.8) == (672, 288)
    assert fit_pixels((700, 1270), (384, 640), 0.8) == (320, 608)
    assert min(fit_pixels((10, 2000), (64, 96), 0.8)) >= 32  # never a zero side


@pytest.mark.parametrize("shape", [(720, 1280), (376, 1242), (48, 64)])
def test_sample_crop_from_the_stored_shape(shape):
    H, W = shape
    seen = set()
    for seed in range(400):
        (h, w), ratio = sample_crop(shape, np.random.default_rng(seed))
        seen.add(ratio)
        assert 1 <= h <= H and 1 <= w <= W  # inside the stored frame: never an enlargement of it
        assert 0.5 * H <= h < H or 0.5 * W <= w < W  # at least one side within [50 %, 100 %) of the stored side
        r = ratio[0] / ratio[1]
        assert abs(w - r * h) <= 1 or abs(h - w / r) <= 1  # the ratio, up to the authors' int truncation
    assert seen == set(AR_RATIOS)
    assert ar_label((4, 3)) == "4/3"


def test_plan_sizes_multiple_of_32_at_most_08_of_ref():
    for seed in range(300):
        for src in ((720, 1280), (376, 1242)):
            p = ar_plan(src, (384, 640), KBR_AR, np.random.default_rng(seed))
            assert p.crop_hw is not None and p.label in {ar_label(r) for r in AR_RATIOS}
            oh, ow = p.out_hw
            assert oh % 32 == 0 and ow % 32 == 0 and oh * ow <= 0.8 * 384 * 640
            assert p.out_hw == fit_pixels(p.crop_hw, (384, 640), 0.8)  # the crop is resized once, by the rule


def test_plan_without_crop():
    never = KBR_AR.model_copy(update=dict(araug=1e-12))
    rng = np.random.default_rng(0)
    assert ar_plan((720, 1280), (384, 640), never, rng).out_hw == (352, 640)  # authors: fit into ref pixels
    assert ar_plan((376, 1242), (192, 640), never, rng).out_hw == (256, 864)
    size = never.model_copy(update=dict(araug_skip="size"))
    assert ar_plan((376, 1242), (192, 640), size, rng).out_hw == (192, 640)  # the dataset's network size
    off = AugConfig.off()
    for src, net in (((720, 1280), (384, 640)), ((376, 1242), (192, 640))):
        p = ar_plan(src, net, off, rng)
        assert p.crop_hw is None and p.out_hw == net and p.label is None  # validation
    with pytest.raises(ValueError):
        ar_plan((720, 1280), (384, 640), never.model_copy(update=dict(araug_skip="nope")), rng)


def test_plan_box_centred_and_other_sizes():
    p = ar_plan((720, 1280), (384, 640), KBR_AR, np.random.default_rng(3))
    y0, x0, h, w = plan_box((720, 1280), p, (720, 1280))
    assert (h, w) == p.crop_hw and y0 == (720 - h) / 2 and x0 == (1280 - w) / 2
    y0, x0, h, w = plan_box((1080, 1920), p, (720, 1280))  # a 1080p video among 720p ones: same share, same aspect
    assert abs(h / p.crop_hw[0] - 1.5) < 0.01 and abs(w / p.crop_hw[1] - 1.5) < 0.01
    y0, x0, h, w = plan_box((480, 640), p, (720, 1280))  # another aspect: still inside
    assert 0 <= y0 and 0 <= x0 and y0 + h <= 480 and x0 + w <= 640


def test_araug_keeps_K_consistent():
    """Project a 3-D point before and after crop + resize: it lands where the image content moved."""
    K = torch.tensor([[[300.0, 0, 319.5], [0, 310.0, 191.5], [0, 0, 1]]], dtype=torch.float64)
    X = torch.tensor([0.4, -0.3, 3.0], dtype=torch.float64)
    u = (K[0] @ X)[:2] / X[2]
    box, size = (40, 100, 300, 400), (256, 320)
    K2 = box_intrinsics(K, box, size)
    u2 = (K2[0] @ X)[:2] / X[2]
    y0, x0, h, w = box
    expect = (u - torch.tensor([x0, y0]) + 0.5) * torch.tensor([size[1] / w, size[0] / h]) - 0.5
    torch.testing.assert_close(u2, expect.double())


@pytest.mark.parametrize("box", [(8, 16, 48, 64), (8.5, 16.5, 47, 63)])  # a fractional box: no half-pixel slip
def test_araug_image_content_follows_K(tmp_path, box):
    # A bright dot at the projection of X must stay at the projection of X under the new K, through the real
    # decode + crop + resize (train.data.load_image), for whole and fractional boxes alike.
    from PIL import Image

    from kbr.train.data import load_image

    K = torch.tensor([[[40.0, 0, 47.5], [0, 40.0, 31.5], [0, 0, 1]]])
    X = torch.tensor([0.325, 0.225, 2.0])  # projects onto pixel centre (54, 36)
    u = ((K[0] @ X)[:2] / X[2]).round().long()
    img = np.zeros((64, 96, 3), np.uint8)
    img[u[1] - 2:u[1] + 3, u[0] - 2:u[0] + 3] = 255
    Image.fromarray(img).save(tmp_path / "dot.png")
    out, _ = load_image(tmp_path / "dot.png", (96, 128), box, draft=False)
    u2 = (box_intrinsics(K, box, (96, 128))[0] @ X)[:2] / X[2]
    w = out[0].double()
    ys, xs = torch.meshgrid(torch.arange(96.0), torch.arange(128.0), indexing="ij")
    centre = torch.stack([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])  # the dot's centre of mass
    torch.testing.assert_close(centre, u2.double(), atol=0.05, rtol=0)


def test_box_intrinsics_fractional_box():
    # A centre crop of odd margin starts at x.5: the projection moves by exactly that half pixel.
    K = torch.tensor([[500.0, 0, 639.5], [0, 500.0, 359.5], [0, 0, 1]], dtype=torch.float64)
    X = torch.tensor([0.3, -0.2, 4.0], dtype=torch.float64)
    u = (K @ X)[:2] / X[2]
    box, size = (100.5, 200.5, 519, 879), (320, 544)
    K2 = box_intrinsics(K, box, size)
    u2 = (K2 @ X)[:2] / X[2]
    expect = (u - torch.tensor([box[1], box[0]]) + 0.5) * torch.tensor([size[1] / box[3], size[0] / box[2]]) - 0.5
    torch.testing.assert_close(u2, expect)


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


def test_color_jitter_is_the_authors_colorjiggle():
    # src/datasets/base_mde.py: kornia's ColorJiggle adds brightness - 1 and scales the contrast about 0 (not the
    # mean); torchvision's (and kornia's ColorJitter) formulas would give 0.2 * 1.2 = 0.24 and a centred contrast.
    x = torch.full((2, 3, 4, 4), 0.2)
    torch.testing.assert_close(color_jitter(x, 1.2, 1.0, 1.0, 0.0), torch.full_like(x, 0.4))
    torch.testing.assert_close(color_jitter(x, 1.0, 1.5, 1.0, 0.0), torch.full_like(x, 0.3))
    torch.testing.assert_close(color_jitter(x, 1.2, 1.5, 1.0, 0.0, order=(1, 0, 2, 3)), torch.full_like(x, 0.5))
    y = torch.rand(3, 3, 8, 8)
    g = torch.get_rng_state()
    color_jitter(y, 1.1, 0.9, 1.2, 0.05, order=(3, 2, 1, 0))
    assert torch.equal(g, torch.get_rng_state())  # the draws are ours: kornia draws nothing


def test_randaug_draws_a_subset_without_replacement():
    from kbr.train.augment import photometric_plan

    cfg = AugConfig(jitter=0, randaug=1.0, cutout=0, randaug_ops=3)
    for seed in range(50):
        ops = [op[1] for op in photometric_plan(cfg, np.random.default_rng(seed), (8, 8)) if op[0] == "randaug"]
        assert len(ops) == 3 and len(set(ops)) == 3


def test_cutout_fill_is_drawn_per_iteration(mini):
    from kbr.train.data import DatasetSpec, SupportDataset

    ds = SupportDataset(DatasetSpec(mini, size=(48, 64)), aug=AugConfig(jitter=0, randaug=0, cutout=1.0, araug=0))
    for batch_seed in range(6):  # every sample of a batch has the batch's fill; batches differ
        fills = {next(a for a in ds[(i, 100 + i, batch_seed)]["meta"]["augs"] if a.startswith("cutout"))
                 for i in range(5)}
        assert len(fills) == 1, fills
    assert len({next(a for a in ds[(0, 1, b)]["meta"]["augs"] if a.startswith("cutout")) for b in range(40)}) > 2


def test_randaug_authors_policy_draws_nine_ops_with_replacement_at_bin_9():
    """aug.randaug_policy=authors: monodepth_benchmark's RandAugment (photometric torchvision ops, bin 9 of 31)."""
    import torchvision.transforms.functional as TF

    from kbr.train.augment import AUTHORS_RANDAUG_OPS, photometric_plan

    cfg = AugConfig(jitter=0, randaug=1.0, cutout=0, randaug_ops=3, randaug_policy="authors")
    plans = [[op for op in photometric_plan(cfg, np.random.default_rng(seed), (8, 8)) if op[0] == "randaug"]
             for seed in range(300)]
    assert all(len(p) == 3 for p in plans)
    assert {op[1] for p in plans for op in p} == set(AUTHORS_RANDAUG_OPS)  # Posterize and Solarize among them
    assert any(len({op[1] for op in p}) < 3 for p in plans)  # with replacement
    assert {round(1 + 0.9 * op[2], 6) for p in plans for op in p} == {0.73, 1.27}  # 1 +- linspace(0, .9, 31)[9]
    x8 = torch.randint(0, 256, (2, 3, 8, 8), dtype=torch.uint8)
    x = x8.float() / 255
    for op, theirs in (("posterize", TF.posterize(x8, 7)), ("solarize", TF.solarize(x8, 178.5)),
                       ("brightness", TF.adjust_brightness(x8, 1.27))):
        torch.testing.assert_close(randaug_op(x, op, 0.3), theirs.float() / 255, atol=1 / 255, rtol=0)
    kbr = AugConfig(jitter=0, randaug=1.0, cutout=0)
    assert kbr.randaug_policy == "kbr" and all(op[1] != "posterize" for s in range(50) for op in
                                               photometric_plan(kbr, np.random.default_rng(s), (8, 8)))
