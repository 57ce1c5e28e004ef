import kornia
import pytest
import torch

from kbr.train.losses import min_reprojection, photometric_error, resize_like, smoothness, ssim


class TestSSIM:
    def test_smoke_shape_identical(self):
        x = torch.rand(2, 3, 10, 12)
        s = ssim(x, x)
        assert s.shape == x.shape
        torch.testing.assert_close(s, torch.ones_like(s), atol=1e-4, rtol=0)

    def test_matches_kornia(self):
        torch.manual_seed(0)
        x, y = torch.rand(2, 3, 16, 20), torch.rand(2, 3, 16, 20)
        for w in (3, 5):
            ours = ssim(x, y, window=w, kernel="gaussian")
            ref = kornia.metrics.ssim(x, y, w, padding="valid")
            r = w // 2
            torch.testing.assert_close(ours[..., r:-r, r:-r], ref, atol=1e-5, rtol=1e-4)

    def test_exception(self):
        with pytest.raises(ValueError):
            ssim(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 9))
        with pytest.raises(ValueError):
            ssim(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8), window=4)
        with pytest.raises(ValueError):
            ssim(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8), kernel="disk")

    def test_gradcheck(self):
        x = torch.rand(1, 1, 5, 5, dtype=torch.float64, requires_grad=True)
        y = torch.rand(1, 1, 5, 5, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda a: ssim(a, y), (x,))


class TestPhotometric:
    def test_zero_on_identical_and_l1_part(self):
        x = torch.rand(1, 3, 8, 8)
        assert photometric_error(x, x).abs().max() < 1e-4
        e = photometric_error(torch.zeros(1, 3, 8, 8), torch.full((1, 3, 8, 8), 0.5), alpha=0.0)
        torch.testing.assert_close(e, torch.full((1, 1, 8, 8), 0.5))

    def test_exception(self):
        with pytest.raises(ValueError):
            photometric_error(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 8))


class TestMinReprojection:
    def test_min_over_supports(self):
        reproj = torch.tensor([[[[0.5, 0.1]], [[0.2, 0.3]]]])  # (1, 2, 1, 2)
        loss, mask = min_reprojection(reproj)
        torch.testing.assert_close(loss, torch.tensor([[[[0.2, 0.1]]]]))
        assert mask.all()

    def test_automask_static_pixels(self):
        # Pixel 0: a warp beats the identity; pixel 1: the un-warped support is already better (static).
        reproj = torch.tensor([[[[0.1, 0.4]], [[0.3, 0.5]]]])
        identity = torch.tensor([[[[0.6, 0.2]], [[0.7, 0.3]]]])
        loss, mask = min_reprojection(reproj, identity, noise=0)
        torch.testing.assert_close(loss, torch.tensor([[[[0.1, 0.2]]]]))
        assert mask.tolist() == [[[[True, False]]]]

    def test_exception(self):
        with pytest.raises(ValueError):
            min_reprojection(torch.rand(1, 2, 3, 3), torch.rand(1, 1, 3, 3))


class TestSmoothness:
    def test_constant_disp_is_zero_and_scale_invariant(self):
        img = torch.rand(1, 3, 8, 8)
        assert smoothness(torch.full((1, 1, 8, 8), 0.3), img) == 0
        d = torch.rand(1, 1, 8, 8)
        torch.testing.assert_close(smoothness(d, img), smoothness(5 * d, img))

    def test_edges_discount(self):
        d = torch.zeros(1, 1, 4, 8)
        d[..., 4:] = 1
        flat, edge = torch.zeros(1, 3, 4, 8), torch.zeros(1, 3, 4, 8)
        edge[..., 4:] = 1
        assert smoothness(d + 0.1, edge) < smoothness(d + 0.1, flat)

    def test_exception_and_gradcheck(self):
        with pytest.raises(ValueError):
            smoothness(torch.rand(1, 2, 4, 4), torch.rand(1, 3, 4, 4))
        d = torch.rand(1, 1, 4, 5, dtype=torch.float64, requires_grad=True) + 0.1
        img = torch.rand(1, 3, 4, 5, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda x: smoothness(x, img), (d,))

    def test_resize_like(self):
        assert resize_like(torch.rand(1, 1, 4, 6), torch.rand(1, 3, 8, 12)).shape == (1, 1, 8, 12)
