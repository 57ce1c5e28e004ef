import pytest
import torch

from train.models import N_SCALES, create_depth_net, create_pose_net, disp_to_depth
from train.objective import compute_loss


def test_disp_to_depth_range():
    scaled, depth = disp_to_depth(torch.tensor([0.0, 1.0]), 0.1, 100.0)
    torch.testing.assert_close(depth, torch.tensor([100.0, 0.1]))
    torch.testing.assert_close(scaled * depth, torch.ones(2))
    with pytest.raises(ValueError):
        disp_to_depth(torch.zeros(1), 1.0, 0.5)


@pytest.mark.parametrize("encoder", ["resnet10t", "convnext_atto"])
def test_dispnet_shapes(encoder):
    net = create_depth_net(encoder, "dispnet")
    out = net(torch.rand(2, 3, 64, 96))
    assert len(out) == N_SCALES
    for s, d in enumerate(out):
        assert d.shape == (2, 1, 64 // 2**s, 96 // 2**s) and 0 <= d.min() and d.max() <= 1
    assert net(torch.rand(1, 3, 32, 160))[0].shape == (1, 1, 32, 160)  # an extreme AR-Aug shape


def test_dpt_shapes_any_size():
    net = create_depth_net("vit_tiny_patch16_224", "dpt", img_size=(64, 96))
    for hw in ((64, 96), (96, 64)):
        out = net(torch.rand(1, 3, *hw))
        assert [tuple(d.shape[-2:]) for d in out] == [(hw[0] // 2**s, hw[1] // 2**s) for s in range(4)]


def test_factory_exceptions():
    with pytest.raises(ValueError):
        create_depth_net("resnet10t", "unet")
    with pytest.raises(ValueError):
        create_depth_net("resnet10t", "dpt")  # not a one-stride encoder
    with pytest.raises(ValueError):
        create_depth_net("resnet10t")(torch.rand(1, 1, 32, 32))


def test_pose_net_intrinsics_scale_with_image():
    net = create_pose_net("resnet10t").eval()
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    T, K = net(a, b)
    assert T.shape == (2, 4, 4) and K.shape == (2, 3, 3)
    assert T[:, :3, 3].abs().max() < 0.1  # small motion at init
    torch.testing.assert_close(T[:, :3, :3] @ T[:, :3, :3].transpose(1, 2), torch.eye(3).expand(2, 3, 3),
                               atol=1e-5, rtol=0)
    assert (K[:, 0, 0] > 0).all() and (K[:, 0, 2] > -0.5).all() and (K[:, 0, 2] < 95.5).all()
    T0, K0 = create_pose_net("resnet10t", learn_K=False)(a, b)
    assert K0 is None
    with pytest.raises(ValueError):
        net(a, b[..., :32])


def test_gradients_reach_depth_pose_and_intrinsics_heads():
    torch.manual_seed(0)
    depth, pose = create_depth_net("resnet10t"), create_pose_net("resnet10t")
    imgs = torch.rand(2, 3, 3, 32, 48)
    loss, stats = compute_loss(depth, pose, imgs, imgs, None)
    loss.backward()
    for name, p in [("depth head", depth.decoder.heads["1"].conv.weight), ("depth encoder", next(depth.parameters())),
                    ("pose", pose.pose.weight), ("focal", pose.focal.weight), ("centre", pose.centre.weight)]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert 0 <= stats["automask"] <= 1


def test_loss_switches():
    depth, pose = create_depth_net("resnet10t"), create_pose_net("resnet10t", learn_K=False)
    imgs = torch.rand(1, 3, 3, 32, 48)
    K = torch.tensor([[[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]]])
    for kw in ({"fwd_pose": True}, {"automask": False}, {"min_reproj": False}):
        loss, _ = compute_loss(depth, pose, imgs, imgs, K, learn_K=False, **kw)
        assert torch.isfinite(loss)
    with pytest.raises(ValueError):
        compute_loss(depth, pose, imgs, imgs, None, learn_K=False)
    with pytest.raises(ValueError):
        compute_loss(depth, pose, imgs[:, 0], imgs[:, 0], K)
