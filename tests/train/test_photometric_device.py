"""Photometric augmentation on the training device (issue 15): loader workers draw each sample's colour
jitter, RandAugment and CutOut (`train.augment.photometric_plan`, the same draws in the same order) and the
trainer applies them per batch where the batch lives (`apply_batch`). Same samples, same augmented views,
same K: the device path changes where the work runs, not what it computes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kbr.train.augment import AugConfig, apply_batch, apply_photometric, photometric, photometric_plan
from kbr.train.data import DatasetSpec, SupportDataset
from kbr.train.loader import build_loader, collate
from kbr.train.trainer import fit
from tests.helpers import tiny_cfg

AUG = AugConfig(jitter=1.0, randaug=1.0, cutout=1.0, araug=0.7, araug_ref=(48, 64))


def _pair(mini):
    spec = DatasetSpec(mini, size=(48, 64))
    loader_side, device_side = SupportDataset(spec, aug=AUG), SupportDataset(spec, aug=AUG, defer_photometric=True)
    return loader_side, device_side


def test_deferred_batches_are_the_loader_batches(mini):
    a, b = _pair(mini)
    for start in range(0, 24, 4):
        keys = [(i % len(a), 100 + i, 7 + start) for i in range(start, start + 4)]  # one batch seed: one size
        ref = collate([a[k] for k in keys])
        deferred = collate([b[k] for k in keys])
        assert "aug" not in deferred and len(deferred["aug_plan"]) == 4
        out = apply_batch(deferred)
        assert "aug_plan" not in out
        for key in ("imgs", "aug", "K"):
            assert torch.equal(out[key], ref[key]), key
        assert [m["augs"] for m in out["meta"]] == [m["augs"] for m in ref["meta"]]


def test_deferred_through_loader_workers(mini):
    a, b = _pair(mini)
    ref = list(build_loader([a], [16], 4, 1, seed=3))
    got = [apply_batch(x) for x in build_loader([b], [16], 4, 1, seed=3)]
    assert len(ref) == len(got) == 4
    for r, g in zip(ref, got):
        assert torch.equal(r["imgs"], g["imgs"]) and torch.equal(r["K"], g["K"])
        torch.testing.assert_close(g["aug"], r["aug"], rtol=0, atol=1e-6)  # worker vs main-process threads


def test_plan_statistics_follow_the_config():
    """What the plan draws has the distributions of the config (so do both paths, which share it)."""
    cfg = AugConfig(jitter=0.5, randaug=0.3, cutout=0.3)
    plans = [photometric_plan(cfg, np.random.default_rng(s), (48, 64)) for s in range(4000)]
    share = {op: np.mean([any(p[0] == op for p in plan) for plan in plans]) for op in ("jitter", "randaug", "cutout")}
    for op, p in (("jitter", 0.5), ("randaug", 0.3), ("cutout", 0.3)):
        assert abs(share[op] - p) < 0.03, (op, share[op])
    b = np.array([p[1] for plan in plans for p in plan if p[0] == "jitter"])
    assert 0.8 <= b.min() and b.max() <= 1.2 and abs(b.mean() - 1.0) < 0.01


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_path_matches_cpu_path():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 3, 96, 128, generator=g)
    cfg = AugConfig(jitter=1.0, randaug=1.0, cutout=1.0)
    for seed in range(50):
        cpu = photometric(x, cfg, np.random.default_rng(seed))
        gpu = apply_photometric(x.cuda(), photometric_plan(cfg, np.random.default_rng(seed), (96, 128))).cpu()
        torch.testing.assert_close(gpu, cpu, rtol=0, atol=2e-3)  # equalize's histogram bins may tip by one level


def test_fit_on_the_device_path_is_the_loader_path(mini, tmp_path):
    logs = {}
    for where in ("loader", "device"):
        fit(tiny_cfg(**{"aug.photometric_on": where, "aug.jitter": 1.0, "aug.randaug": 1.0, "aug.cutout": 1.0}),
            [mini], tmp_path / where, device="cpu", max_steps=3, progress=False)
        logs[where] = [json.loads(x)["loss"] for x in (tmp_path / where / "log.jsonl").read_text().splitlines()
                       if '"loss"' in x]
    assert len(logs["loader"]) == 3 and logs["device"] == logs["loader"]
