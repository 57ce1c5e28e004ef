import math

import pytest
import torch

from kbr.train.geometry import (
    crop_intrinsics,
    flip_intrinsics,
    intrinsics_matrix,
    invert_pose,
    pose_vec_to_mat,
    reproject,
    scale_intrinsics,
    warp,
)


def _K(B=1, f=20.0, cx=15.5, cy=11.5, dtype=torch.float32):
    return torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=dtype).expand(B, 3, 3).clone()


def _project(K, X):
    x = K @ X
    return x[:2] / x[2]


class TestPose:
    def test_smoke_shapes(self):
        T = pose_vec_to_mat(torch.zeros(3, 3), torch.zeros(3, 3))
        assert T.shape == (3, 4, 4)
        torch.testing.assert_close(T, torch.eye(4).expand(3, 4, 4))

    def test_inverse(self):
        T = pose_vec_to_mat(torch.tensor([[0.1, -0.2, 0.3]]), torch.tensor([[1.0, 2.0, -0.5]]))
        torch.testing.assert_close(invert_pose(T) @ T, torch.eye(4)[None], atol=1e-6, rtol=0)

    def test_rotation_about_y(self):
        T = pose_vec_to_mat(torch.tensor([[0.0, math.pi / 2, 0.0]]), torch.zeros(1, 3))
        torch.testing.assert_close(T[0, :3, :3] @ torch.tensor([0.0, 0, 1]), torch.tensor([1.0, 0, 0]), atol=1e-6,
                                   rtol=0)

    def test_exception(self):
        with pytest.raises(ValueError):
            pose_vec_to_mat(torch.zeros(2, 4), torch.zeros(2, 3))
        with pytest.raises(ValueError):
            invert_pose(torch.zeros(4, 4))

    def test_gradcheck(self):
        aa = torch.tensor([[0.1, 0.2, -0.1]], dtype=torch.float64, requires_grad=True)
        t = torch.tensor([[0.3, 0.0, 0.1]], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(pose_vec_to_mat, (aa, t))


class TestIntrinsics:
    def test_scale_keeps_projection(self):
        K = _K()[0].double()
        X = torch.tensor([0.3, -0.2, 2.0], dtype=torch.float64)
        u = _project(K, X)
        K2 = scale_intrinsics(K, 0.5, 2.0)
        torch.testing.assert_close(_project(K2, X), (u + 0.5) * torch.tensor([0.5, 2.0], dtype=torch.float64) - 0.5)

    def test_crop_flip(self):
        K = _K()[0]
        torch.testing.assert_close(crop_intrinsics(K, 3, 4)[:2, 2], torch.tensor([12.5, 7.5]))
        torch.testing.assert_close(flip_intrinsics(K, 32)[0, 2], torch.tensor(15.5))  # centred: unchanged
        torch.testing.assert_close(flip_intrinsics(flip_intrinsics(K, 40), 40), K)

    def test_matrix_gradcheck(self):
        args = [torch.rand(2, dtype=torch.float64, requires_grad=True) + 1 for _ in range(4)]
        assert torch.autograd.gradcheck(intrinsics_matrix, args)

    def test_exception(self):
        with pytest.raises(ValueError):
            scale_intrinsics(torch.eye(4), 1, 1)


class TestWarp:
    def test_identity_pose_reproduces_image(self):
        img = torch.rand(2, 3, 24, 32)
        depth = 1 + torch.rand(2, 1, 24, 32) * 5
        out, valid = warp(img, depth, torch.eye(4).expand(2, 4, 4), _K(2))
        torch.testing.assert_close(out, img, atol=1e-5, rtol=0)
        assert valid.all()

    def test_known_translation_shift(self):
        # Camera moves +0.5 m along x at depth 5 m with f = 20: the scene appears 2 px further left, so the
        # target pixel u samples the support at u - 2.
        B, H, W, f, Z, tx = 1, 24, 32, 20.0, 5.0, 0.5
        img = torch.arange(W, dtype=torch.float32).expand(B, 1, H, W).clone()
        T = pose_vec_to_mat(torch.zeros(1, 3), torch.tensor([[-tx, 0.0, 0.0]]))  # points into the support frame
        out, valid = warp(img, torch.full((B, 1, H, W), Z), T, _K(B, f))
        shift = f * tx / Z
        torch.testing.assert_close(out[..., 4:], img[..., 4:] - shift, atol=1e-4, rtol=0)
        assert not valid[..., 0].any() and valid[..., 4:].all()

    def test_reproject_shapes_and_behind_camera(self):
        T = pose_vec_to_mat(torch.zeros(1, 3), torch.tensor([[0.0, 0.0, -10.0]]))  # everything behind
        grid, valid = reproject(torch.ones(1, 1, 6, 8), T, _K(1, 5.0, 3.5, 2.5))
        assert grid.shape == (1, 6, 8, 2) and valid.shape == (1, 1, 6, 8) and not valid.any()

    def test_exception(self):
        with pytest.raises(ValueError):
            warp(torch.rand(1, 3, 8, 8), torch.rand(1, 1, 8, 9), torch.eye(4)[None], _K())
        with pytest.raises(ValueError):
            reproject(torch.rand(1, 2, 8, 8), torch.eye(4)[None], _K())

    def test_gradcheck(self):
        img = torch.rand(1, 1, 5, 6, dtype=torch.float64)
        depth = (2 + torch.rand(1, 1, 5, 6, dtype=torch.float64)).requires_grad_()
        T = pose_vec_to_mat(torch.tensor([[0.01, 0.02, 0.0]], dtype=torch.float64),
                            torch.tensor([[0.05, 0.0, 0.02]], dtype=torch.float64)).requires_grad_()
        K = _K(1, 4.0, 2.5, 2.0, torch.float64).requires_grad_()
        assert torch.autograd.gradcheck(lambda d, t, k: warp(img, d, t, k)[0], (depth, T, K), atol=1e-5)
