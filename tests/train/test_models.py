import pytest
import torch

from kbr.train.models.depth import depth_to_disp, disp_to_depth
from kbr.train.models.dpt import ViTEncoder, dpt_hooks, interpolate_rel_pos_bias
from kbr.train.models.encoders import N_SCALES
from kbr.train.models.factory import count_params, create_depth_net, create_pose_net, format_param_counts, param_counts
from kbr.train.objective import compute_loss


def test_disp_to_depth_range():
    scaled, depth = disp_to_depth(torch.tensor([0.0, 1.0]), 0.1, 100.0)
    torch.testing.assert_close(depth, torch.tensor([100.0, 0.1]))
    torch.testing.assert_close(scaled * depth, torch.ones(2))
    with pytest.raises(ValueError):
        disp_to_depth(torch.zeros(1), 1.0, 0.5)
    sig = torch.rand(50)
    torch.testing.assert_close(depth_to_disp(disp_to_depth(sig, 0.1, 100.0)[1], 0.1, 100.0), sig, atol=1e-5, rtol=0)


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
    for hw in ((64, 96), (96, 64), (80, 112)):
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
                    ("pose", pose.pose[-1].weight), ("focal", pose.focal[0].weight),
                    ("centre", pose.centre[-1].weight)]:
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


# ---------------------------------------------------------------- pose and intrinsics decoders (issue 13)
def _head_params(c: int, cout: int) -> int:  # 2 x (3x3 conv c->c) + 1x1 conv c->cout
    return 2 * (9 * c * c + c) + c * cout + cout


def test_pose_decoders_as_published():
    net = create_pose_net("resnet10t")  # last map: 512 channels
    n = param_counts(create_depth_net("resnet10t"), net)
    assert n["pose.squeeze"] == 512 * 256 + 256
    assert n["pose.pose"] == _head_params(256, 6) == 1_181_702
    assert n["pose.intrinsics"] == 2 * _head_params(256, 2) == 2_361_348  # the paper's "about 2 M"
    assert n["pose"] == n["pose.encoder"] + n["pose.squeeze"] + n["pose.pose"] + n["pose.intrinsics"]
    assert n["depth"] == n["depth.encoder"] + n["depth.decoder"]
    for head in (net.pose, net.focal, net.centre):
        assert [m.kernel_size for m in head if isinstance(m, torch.nn.Conv2d)] == [(3, 3), (3, 3), (1, 1)]
    line = format_param_counts(n)
    assert "intrinsics heads 2,361,348" in line and f"depth {n['depth']:,}" in line
    assert "intrinsics" not in format_param_counts(param_counts(create_depth_net("resnet10t"),
                                                               create_pose_net("resnet10t", learn_K=False)))


def test_pose_heads_pool_after_the_convs():
    torch.manual_seed(0)
    net = create_pose_net("resnet10t").eval()
    a, b = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    T, K = net(a, b)
    with torch.no_grad():
        f = net.squeeze(net.encoder((torch.cat([a, b], 1) - net.mean) / net.std)[-1])
        assert f.shape[-2:] == (2, 3)  # a map, not a vector: the 3x3 convs see neighbours
        v = 0.01 * net.pose(f).mean((2, 3))
        focal = torch.nn.functional.softplus(net.focal(f).mean((2, 3)))
        centre = torch.sigmoid(net.centre(f).mean((2, 3)))
    torch.testing.assert_close(T[:, :3, 3], v[:, 3:])
    torch.testing.assert_close(K[0, 0, 0], focal[0, 0] * 96)
    torch.testing.assert_close(K[0, 1, 1], focal[0, 1] * 64)
    torch.testing.assert_close(K[0, 0, 2], centre[0, 0] * 96 - 0.5)
    torch.testing.assert_close(K[0, 1, 2], centre[0, 1] * 64 - 0.5)


def test_linear_pose_head_is_a_linear_layer_on_the_pooled_feature():
    # tiny's head (issue 16): pool the squeezed map, then one linear layer per output; kbr keeps the conv heads
    from kbr.train.config import ConfigError, load_config
    from kbr.train.models.factory import build_pose_net

    torch.manual_seed(0)
    net = create_pose_net("resnet10t", head="linear").eval()
    n = param_counts(create_depth_net("resnet10t"), net)
    assert n["pose.pose"] == 256 * 6 + 6 and n["pose.intrinsics"] == 2 * (256 * 2 + 2)
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    T, K = net(a, b)
    with torch.no_grad():
        f = net.squeeze(net.encoder((torch.cat([a, b], 1) - net.mean) / net.std)[-1]).mean((2, 3))
        lin = net.pose[1]
        v = 0.01 * (f @ lin.weight[:, :, 0, 0].T + lin.bias)
    torch.testing.assert_close(T[:, :3, 3], v[:, 3:])
    assert load_config("tiny").model.pose.head == "linear"
    assert all(load_config(c).model.pose.head == "conv" for c in ("kbr", "kbr_pp"))
    assert isinstance(build_pose_net(load_config("tiny").model.pose).pose[0], torch.nn.AdaptiveAvgPool2d)
    with pytest.raises(ConfigError, match="model.pose.head"):
        load_config("tiny", ["model.pose.head=mlp"])


def test_learned_K_from_the_first_support_pair():
    torch.manual_seed(0)
    depth, pose = create_depth_net("resnet10t").eval(), create_pose_net("resnet10t").eval()
    imgs = torch.rand(2, 3, 3, 32, 48)
    with torch.no_grad():
        fx1 = pose(imgs[:, 0], imgs[:, 1])[1][:, 0, 0].mean() / 48
        fx2 = pose(imgs[:, 0], imgs[:, 2])[1][:, 0, 0].mean() / 48
        assert abs(float(fx1 - fx2)) > 1e-6  # the pairs disagree, so the choice shows
        _, first = compute_loss(depth, pose, imgs, imgs, None)
        _, mean = compute_loss(depth, pose, imgs, imgs, None, k_pair="mean")
    assert first["fx"] == pytest.approx(float(fx1), rel=1e-5)
    assert mean["fx"] == pytest.approx(float(fx1 + fx2) / 2, rel=1e-5)
    with pytest.raises(ValueError, match="k_pair"):
        compute_loss(depth, pose, imgs, imgs, None, k_pair="last")


# ---------------------------------------------------------------- DPT on BEiT (issue 13)
def _small_beit(name: str = "beit_base_patch16_224", **kw) -> ViTEncoder:
    return ViTEncoder(name, embed_dim=64, num_heads=2, **kw)


def test_dpt_block_indices():
    assert dpt_hooks(24) == (5, 11, 17, 23) and dpt_hooks(12) == (2, 5, 8, 11)
    large = _small_beit("beit_large_patch16_384")  # BEiT-L's 24 blocks, narrow
    assert large.hooks == (5, 11, 17, 23) and len(large.model.blocks) == 24
    base = _small_beit()
    assert base.hooks == (2, 5, 8, 11) and len(base.model.blocks) == 12
    assert len(_small_beit(hooks=(0, 1, 2, 3)).model.blocks) == 4  # blocks after the last hook are dropped
    with pytest.raises(ValueError, match="hooks"):
        _small_beit(hooks=(3, 2, 1, 0))


@pytest.mark.parametrize("name", ["beit_base_patch16_224", "vit_tiny_patch16_224"])
def test_dpt_reads_the_hooked_blocks(name):
    torch.manual_seed(0)
    enc = _small_beit(name) if name.startswith("beit") else ViTEncoder(name)
    seen = {}
    for i, blk in enumerate(enc.model.blocks):
        blk.register_forward_hook(lambda m, a, out, i=i: seen.__setitem__(i, out))
    x = torch.randn(2, 3, 48, 80)
    tokens = enc.tokens(x)
    assert len(tokens) == 4
    for i, (fmap, prefix) in zip(enc.hooks, tokens):
        assert fmap.shape == (2, enc.model.embed_dim, 3, 5)
        out = seen[i]
        n_prefix = out.shape[1] - 15
        torch.testing.assert_close(fmap.flatten(2).transpose(1, 2), out[:, n_prefix:], rtol=0, atol=0)
        torch.testing.assert_close(prefix[:, :1], out[:, :1], rtol=0, atol=0)


def test_beit_at_its_own_size_is_timm_beit():
    import timm

    torch.manual_seed(0)
    enc = _small_beit()
    with torch.no_grad():
        for t in enc.relative_position_bias_tables:  # timm initialises them to 0: make them matter
            t.normal_()
    ref = timm.create_model("beit_base_patch16_224", num_classes=0, embed_dim=64, num_heads=2).eval()
    missing, unexpected = ref.load_state_dict(enc.model.state_dict(), strict=False)
    assert not unexpected and all("relative_position_bias_table" in k or k.startswith("fc_norm") for k in missing)
    with torch.no_grad():
        for blk, t in zip(ref.blocks, enc.relative_position_bias_tables):
            blk.attn.relative_position_bias_table.copy_(t)
        x = torch.randn(1, 3, 224, 224)
        want = ref.forward_intermediates(x, indices=list(enc.hooks), return_prefix_tokens=True,
                                         intermediates_only=True)
        got = enc.eval().tokens(x)
    for (fw, pw), (fg, pg) in zip(want, got):
        torch.testing.assert_close(fg, fw, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(pg, pw, rtol=1e-4, atol=1e-4)


def test_rel_pos_bias_interpolation():
    window, grid = (3, 5), (4, 7)
    rows, cols = 2 * window[0] - 1, 2 * window[1] - 1
    sub = torch.arange(rows, dtype=torch.float).view(rows, 1, 1).expand(rows, cols, 2).reshape(-1, 2)
    table = torch.cat([sub, torch.tensor([[100.0] * 2, [200.0] * 2, [300.0] * 2])]).requires_grad_()
    bias = interpolate_rel_pos_bias(table, window, grid)
    n = grid[0] * grid[1]
    assert bias.shape == (1, 2, n + 1, n + 1)
    b = bias[0, 0, 1:, 1:].reshape(*grid, *grid)  # (query row, col, key row, col)
    # the table holds the row offset only: so does the bias (a width-major reading would mix in columns)
    torch.testing.assert_close(b, b[:, :1, :, :1].expand_as(b))
    by_offset = {}
    for qi in range(grid[0]):
        for ki in range(grid[0]):
            by_offset.setdefault(qi - ki, set()).add(round(float(b[qi, 0, ki, 0].detach()), 4))
    assert all(len(v) == 1 for v in by_offset.values())
    values = [by_offset[d].pop() for d in sorted(by_offset)]
    assert values == sorted(values) and len(set(values)) == len(values) and values[0] == 0 and values[-1] == rows - 1
    assert (bias[0, :, 0, 1:] == 100).all() and (bias[0, :, 1:, 0] == 200).all() and (bias[0, :, 0, 0] == 300).all()
    bias.sum().backward()
    assert table.grad.abs().sum() > 0  # the stored table keeps training
    same = interpolate_rel_pos_bias(table.detach(), window, window)
    from timm.models.beit import gen_relative_position_index
    idx = gen_relative_position_index(window)
    torch.testing.assert_close(same[0], table.detach()[idx.view(-1)].view(16, 16, 2).permute(2, 0, 1))


@pytest.fixture(scope="module")
def beit_b():
    torch.manual_seed(0)
    return create_depth_net("beit_base_patch16_224", "dpt")


def test_beit_takes_any_multiple_of_16(beit_b):
    assert beit_b.encoder.hooks == (2, 5, 8, 11)
    for hw in ((96, 160), (112, 176), (48, 240), (224, 224), (80, 48)):
        x = torch.rand(1, 3, *hw)
        assert beit_b.encoder.tokens(x)[0][0].shape[-2:] == (hw[0] // 16, hw[1] // 16)  # no resize inside
        out = beit_b(x)
        assert [tuple(d.shape[-2:]) for d in out] == [(hw[0] // 2**s, hw[1] // 2**s) for s in range(4)]
        assert all(0 <= d.min() and d.max() <= 1 for d in out)
    with pytest.raises(ValueError, match="multiples of the patch size 16"):
        beit_b(torch.rand(1, 3, 100, 160))


def test_dpt_every_parameter_gets_a_gradient(beit_b):
    assert beit_b.decoder.fusion[3].res1 is None  # the deepest fusion has no skip input
    assert all(f.res1 is not None for f in beit_b.decoder.fusion[:3])
    beit_b.zero_grad(set_to_none=True)
    sum(d.mean() for d in beit_b(torch.rand(2, 3, 80, 112))).backward()
    missing = [n for n, p in beit_b.named_parameters() if p.grad is None]
    assert missing == []
    assert count_params(beit_b) == count_params(beit_b.encoder) + count_params(beit_b.decoder)
