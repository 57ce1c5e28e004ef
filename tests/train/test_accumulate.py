"""Gradient accumulation (``optim.accumulate``), as the authors' Lightning ``accumulate_grad_batches: 2``
(cfg/kbr/default.yaml): the gradient of N micro-batches is the gradient of their union, epochs count loader
batches while the schedule counts optimizer steps, and a killed run resumes to the uninterrupted one."""

from __future__ import annotations

import json

import pytest
import torch

from kbr.train.config import ConfigError, load_config
from kbr.train.trainer import build_run, fit, train_step
from tests.helpers import tiny_cfg


def _grads(cfg: dict, batches: list[dict]) -> torch.Tensor:
    torch.manual_seed(0)
    run = build_run(cfg, torch.device("cpu"), total=10, drop_at=10)
    run.model.eval()  # batch norm from running statistics: a batch of 4 and two of 2 then see the same maths
    train_step(run, batches)
    return torch.cat([p.grad.flatten() for p in run.model.parameters() if p.grad is not None])


def test_two_micro_batches_give_the_gradient_of_their_union():
    g = torch.Generator().manual_seed(3)
    imgs = torch.rand(4, 3, 3, 48, 64, generator=g)
    aug = (imgs + 0.05 * torch.rand(imgs.shape, generator=g)).clamp(0, 1)
    whole = _grads(tiny_cfg(**{"optim.accumulate": 1}), [{"imgs": imgs, "aug": aug, "K": None}])
    halves = _grads(tiny_cfg(**{"optim.accumulate": 2}),
                    [{"imgs": imgs[i:i + 2], "aug": aug[i:i + 2], "K": None} for i in (0, 2)])
    rel = (halves - whole).norm() / whole.norm()
    # not bit-equal: the automask's tie-breaking noise (train/losses.py min_reprojection) is drawn per call,
    # which flips a few near-tie pixels; measured 2e-4 (also in float64)
    assert whole.norm() > 0 and rel < 2e-3, rel
    one_half = _grads(tiny_cfg(**{"optim.accumulate": 2}), [{"imgs": imgs[:2], "aug": aug[:2], "K": None}])
    assert (one_half - whole).norm() / whole.norm() > 0.05  # the check can fail: half the data is not the union


def _log(path):
    return [json.loads(x) for x in (path / "log.jsonl").read_text().splitlines()]


def test_fit_steps_once_per_accumulation_and_resumes_exactly(mini, tmp_path):
    # 10 images an epoch in batches of 2: 5 loader batches, so steps of 2, 2 and the rest 1 (Lightning's rule)
    cfg = tiny_cfg(**{"optim.accumulate": 2, "data.n_per_epoch": "{default: 10}"})
    full = fit(cfg, [mini], tmp_path / "full", device="cpu", max_steps=5, progress=False)
    assert full["steps"] == 5 and full["epochs"] == full["total_steps"] // 3
    resolved = load_config(tmp_path / "full" / "config.yaml").resolved
    assert (resolved["batches_per_epoch"], resolved["steps_per_epoch"], resolved["accumulate"]) == (5, 3, 2)
    steps = [r for r in _log(tmp_path / "full") if "loss" in r]
    assert [r["epoch"] for r in steps] == [1, 1, 1, 2, 2]
    assert [r["step"] for r in steps] == [1, 2, 3, 4, 5]

    run = tmp_path / "run"

    def kill(step, rec):
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(cfg, [mini], run, device="cpu", max_steps=5, progress=False, on_step=kill)
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert (ck["step"], ck["batch_in_epoch"]) == (2, 4)  # saved mid-epoch, after 4 of the 5 batches
    resumed = fit(cfg, [mini], run, device="cpu", max_steps=5, progress=False)
    assert resumed["resumed"] and resumed["steps"] == 5

    def params(p):
        c = torch.load(p, map_location="cpu", weights_only=False)["model"]
        return torch.cat([v.flatten().float() for part in ("depth", "pose") for v in c[part].values()])

    torch.testing.assert_close(params(run / "last.pt"), params(tmp_path / "full" / "last.pt"))

    other = tiny_cfg(**{"optim.accumulate": 1, "data.n_per_epoch": "{default: 10}"})
    with pytest.raises(ConfigError, match="another optimiser or schedule .optim.accumulate: 2 -> 1"):
        fit(other, [mini], run, device="cpu", max_steps=6, progress=False)


def test_kbr_accumulates_two_and_tiny_one():
    assert load_config("kbr").optim.accumulate == 2
    assert load_config("kbr_pp").optim.accumulate == 2
    assert load_config("tiny").optim.accumulate == 1
    with pytest.raises(ConfigError, match="optim.accumulate"):
        load_config("kbr", ["optim.accumulate=0"])
