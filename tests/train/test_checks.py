import pydantic
import pytest
import torch

from kbr.train.checks import check_shape
from kbr.train.config import ConfigError, DepthConfig, LossConfig, ModelConfig, load_config, parse_config
from kbr.train.models.factory import build_depth_net


def test_check_shape_patterns():
    x = torch.zeros(2, 3, 4, 5)
    check_shape(x, "B 3 H W", "x")
    check_shape(x, ["B", 3, "H", "W"], "x")
    check_shape(x, "* 4 5", "x")
    check_shape(x, "2 3 *", "x")
    check_shape(x, "*", "x")
    for bad in ("B 1 H W", "B 3 H", "* 4 4", "3 *", "B 3 H W C"):
        with pytest.raises(ValueError, match=r"x must be \("):
            check_shape(x, bad, "x")
    with pytest.raises(TypeError):
        check_shape(x.numpy(), "B 3 H W", "x")


def test_config_sections():
    cfg = load_config("kbr_pp")
    m = cfg.model
    assert isinstance(m, ModelConfig) and m.depth.decoder == "dpt" and m.depth.img_size is None and m.pose.learn_K
    assert load_config("kbr", ["loss.automask=true"]).loss == LossConfig()
    assert cfg.optim.schedule(10) == (600, 400)
    assert cfg.replace("optim", total_steps=30).optim.schedule(10) == (30, 20)
    with pytest.raises(ConfigError, match="model.depth.encoder is required"):
        parse_config({**cfg.to_dict(), "model": {"depth": {}, "pose": {"encoder": "resnet10t"}}})
    with pytest.raises(pydantic.ValidationError):  # frozen: a section is never changed in place
        cfg.optim.lr = 1.0


def test_build_depth_net_from_section():
    net = build_depth_net(DepthConfig(encoder="resnet10t"))
    d = DepthConfig(encoder="resnet10t")
    assert (net.decoder_name, net.min_depth, net.max_depth) == (d.decoder, d.min_depth, d.max_depth)
    dpt_cfg = DepthConfig(encoder="vit_tiny_patch16_224", decoder="dpt", img_size=(64, 96))
    dpt = build_depth_net(dpt_cfg, pretrained=False)
    assert dpt(torch.rand(1, 3, 64, 96))[0].shape == (1, 1, 64, 96)
