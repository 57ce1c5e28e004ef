"""The collapse detector (train/monitor.py) and its warnings in a real run's log and summary."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from kbr.train.config import DepthConfig
from kbr.train.models.factory import build_depth_net
from kbr.train.monitor import CollapseMonitor, disparity_spread, validation_spread
from kbr.train.trainer import fit
from tests.helpers import make_dataset, tiny_cfg


def test_disparity_spread_is_relative_and_zero_for_a_constant():
    assert disparity_spread(torch.full((2, 1, 4, 5), 10.0)) == 0.0
    d = torch.tensor([1.0, 3.0]).view(1, 1, 1, 2)
    assert disparity_spread(d) == pytest.approx(0.5)  # std 1 / mean 2
    assert disparity_spread(7 * d) == pytest.approx(0.5)  # monocular depth has no scale
    with pytest.raises(ValueError):
        disparity_spread(torch.ones(2, 4, 5))


def test_constant_depth_warns_once_while_it_lasts_and_again_when_it_returns():
    m = CollapseMonitor(min_spread=0.01, patience=1)
    assert m.validation(50, 0.3) is None
    w = m.validation(100, 0.0)
    assert w["warning"] == "constant_depth" and w["step"] == 100 and "constant depth" in w["message"]
    assert m.validation(150, 0.001) is None  # still collapsed: no second warning
    assert m.validation(200, 0.2) is None  # recovered
    assert m.validation(250, 0.005)["step"] == 250
    assert [x["step"] for x in m.warnings] == [100, 250] and len(m.summary()) == 2
    assert m.validation(300, None) is None


def test_constant_depth_needs_two_low_validations_in_a_row():
    m = CollapseMonitor()  # patience 2: a fresh net's first validation may dip below 0.01 and recover
    assert m.validation(50, 0.008) is None and m.validation(100, 0.12) is None
    assert m.validation(150, 0.004) is None
    assert m.validation(200, 0.0)["step"] == 200 and len(m.warnings) == 1


def test_automask_warns_when_the_masked_share_stays_high():
    m = CollapseMonitor(max_masked=0.8, window=10)
    # `automask` is the share of pixels a warped support won; 0.1 means 90 % masked
    assert all(m.train_step(s, 0.1) is None for s in range(1, 10))  # not yet a full window
    w = m.train_step(10, 0.1)
    assert w["warning"] == "automask" and w["value"] == pytest.approx(0.9)
    healthy = CollapseMonitor(max_masked=0.8, window=10)
    assert all(healthy.train_step(s, 0.95) is None for s in range(1, 40))
    # one bad step in a healthy window is not "staying above"
    spiky = CollapseMonitor(max_masked=0.8, window=10)
    assert all(spiky.train_step(s, 0.0 if s == 20 else 0.9) is None for s in range(1, 40))
    assert healthy.warnings == [] and spiky.warnings == []


def test_a_saturated_depth_net_has_no_spread():
    torch.manual_seed(0)
    net = build_depth_net(DepthConfig(encoder="resnet10t"))
    images = torch.rand(4, 3, 64, 96)
    fresh = validation_spread(net, images, 0.1, 100.0)
    with torch.no_grad():  # push every output's sigmoid to 1: the collapse of issue 16 (disparity 10.0 everywhere)
        net.decoder.heads["1"].conv.bias.fill_(60.0)
    assert fresh > 0
    assert validation_spread(net, images, 0.1, 100.0) == 0.0
    assert net.training  # restored


def test_fit_warns_in_the_log_and_the_summary(tmp_path):
    # A camera that never moves: every frame of a video is its first one, so the un-warped supports always match
    # and the automask removes almost every pixel.
    data = make_dataset(tmp_path, "static", videos=1, segments=1, per_segment=12, val_last=3)
    frames = sorted((data / "frames").rglob("*.png"))
    for f in frames[1:]:
        shutil.copy(frames[0], f)
    cfg = tiny_cfg(**{"optim.total_steps": 60, "aug.araug": 0, "train.ckpt_every": 60})  # a checkpoint at the end only
    summary = fit(cfg, [data], tmp_path / "run", device="cpu", progress=False)
    recs = [json.loads(line) for line in open(tmp_path / "run" / "log.jsonl")]
    warned = [r for r in recs if "warning" in r]
    assert any(r["warning"] == "automask" for r in warned), recs[-5:]
    assert summary["warnings"] and any("automask" in m for m in summary["warnings"])
    assert all(r["message"] in summary["warnings"] for r in warned)
    val = [r for r in recs if "val_loss" in r]
    assert val and all(r["val_disp_spread"] >= 0 for r in val)  # every validation measures the spread


def test_a_collapse_after_an_init_pose_net_suggests_a_fresh_one(tmp_path, mini):
    from kbr.train.start import collapse_hint, plan_start
    from kbr.train.trainer import fit
    from tests.helpers import tiny_cfg

    fit(tiny_cfg(), [mini], tmp_path / "a", device="cpu", max_steps=1, progress=False)
    both = plan_start(tiny_cfg(), tmp_path / "b", False, tmp_path / "a" / "last.pt")
    depth = plan_start(tiny_cfg(), tmp_path / "b", False, tmp_path / "a" / "last.pt", ("depth",))
    assert collapse_hint(both.weights) == "; the pose net came from --init: try --init-nets depth (a fresh pose net)"
    assert collapse_hint(depth.weights) == "" and collapse_hint(plan_start(tiny_cfg(), tmp_path / "b", False,
                                                                           None).weights) == ""
    m = CollapseMonitor(patience=1, hint=collapse_hint(both.weights))
    assert m.validation(100, 1e-5)["message"].endswith("whatever the loss does; the pose net came from --init: try "
                                                       "--init-nets depth (a fresh pose net)")
