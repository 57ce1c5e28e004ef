import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from kbr.train import objective
from kbr.train.config import ConfigError, list_configs, load_config
from kbr.train.export import is_kbr_checkpoint, load_depth_net
from kbr.train.schedule import lr_lambda
from kbr.train.trainer import fit
from tests.helpers import tiny_cfg

ROOT = Path(__file__).resolve().parents[2]


def test_configs_resolve():
    names = list_configs()
    for n in ("kbr", "kbr_pp", "fwd_pose", "fixed_supp", "fixed_k", "no_araug", "no_aug", "tiny"):
        assert n in names
        cfg = load_config(n)
        assert cfg.optim.lr > 0 and "base" not in cfg.to_dict()
    assert load_config("kbr_pp").model.depth.decoder == "dpt"
    assert load_config("fwd_pose").model.pose.fwd_pose is True
    assert load_config("fixed_k").model.pose.learn_K is False
    assert load_config("fixed_supp").data.fixed_supp is True
    assert load_config("no_aug").aug.flip == 0
    assert load_config("kbr", ["optim.lr=2e-4"]).optim.lr == 2e-4
    with pytest.raises(ConfigError):
        load_config("nope")
    with pytest.raises(ConfigError):
        load_config("kbr", ["optim.lrr=1"])
    with pytest.raises(ConfigError):
        load_config("kbr", ["optim.lr"])


def test_schedule():
    f = lr_lambda(warmup=4, total=30, drop_at=20, gamma=0.1)
    assert f(0) == 0.25 and f(3) == 1.0 and f(19) == 1.0 and f(20) == pytest.approx(0.1)


def _params(path):
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return ck, torch.cat([v.flatten().float() for v in ck["model"]["depth"].values()])


def test_fit_checkpoints_and_exact_resume(mini, tmp_path):
    cfg = tiny_cfg()
    full = fit(cfg, [mini], tmp_path / "full", device="cpu", max_steps=4, progress=False)
    assert full["steps"] == 4 and full["skipped"] == 0
    run = tmp_path / "run"
    for name in ("config.yaml", "log.jsonl", "last.pt", "best.pt"):
        assert (tmp_path / "full" / name).is_file()

    def kill(step, rec):
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(cfg, [mini], run, device="cpu", max_steps=4, progress=False, on_step=kill)
    ck, _ = _params(run / "last.pt")
    assert ck["step"] == 2  # ckpt_every = 2: the kill at step 3 lost one step
    resumed = fit(cfg, [mini], run, device="cpu", max_steps=4, progress=False)
    assert resumed["resumed"] and resumed["steps"] == 4
    steps = [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]
    assert steps[-1] == 4 and 3 in steps
    _, a = _params(tmp_path / "full" / "last.pt")
    _, b = _params(run / "last.pt")
    torch.testing.assert_close(a, b)  # the resumed run is the uninterrupted run


def test_non_finite_loss_is_skipped(mini, tmp_path, monkeypatch):
    real = objective.compute_loss
    calls = {"n": 0}

    def flaky(*args, **kw):
        loss, stats = real(*args, **kw)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] == 2 else loss), stats

    monkeypatch.setattr(objective, "compute_loss", flaky)
    cfg = tiny_cfg(**{"train.ckpt_every": 100})
    s = fit(cfg, [mini], tmp_path / "nan", device="cpu", max_steps=3, progress=False)
    assert s["skipped"] == 1 and s["steps"] == 3
    ck, p = _params(tmp_path / "nan" / "last.pt")
    assert torch.isfinite(p).all() and ck["skipped"] == 1


def test_export_loader(mini, tmp_path):
    fit(tiny_cfg(), [mini], tmp_path / "r", device="cpu", max_steps=1, progress=False)
    path = tmp_path / "r" / "last.pt"
    assert is_kbr_checkpoint(path) and not is_kbr_checkpoint(tmp_path / "r" / "config.yaml")
    torch.save({"a": 1}, tmp_path / "other.pt")
    assert not is_kbr_checkpoint(tmp_path / "other.pt")
    model = load_depth_net(path)
    y = model(torch.rand(1, 3, 48, 64))
    assert y.shape == (1, 1, 48, 64) and (y >= 0.01 - 1e-6).all() and (y <= 10 + 1e-5).all()
    from kbr.eval.predict import LOADERS, load_model

    LOADERS[:] = [x for x in LOADERS if x.name != "kbr"]  # an earlier test may have registered it
    try:  # eval finds the train loader by itself
        assert load_model(path)(torch.rand(1, 3, 48, 64)).shape == (1, 1, 48, 64)
    finally:
        LOADERS[:] = [x for x in LOADERS if x.name != "kbr"]


def test_cli(mini, tmp_path):
    from kbr.train.cli import app

    r = CliRunner().invoke(app, ["fit", "--config", "tiny", "--data", str(mini), "--out", str(tmp_path / "c"),
                                 "--max-steps", "1", "--device", "cpu", "--no-progress", "--set", "data.workers=0",
                                 "--set", "data.size=[48, 64]", "--set", "data.batch_size=2"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "c" / "last.pt").is_file()
    bad = CliRunner().invoke(app, ["fit", "--config", "nope", "--data", str(mini), "--out", str(tmp_path / "d")])
    assert bad.exit_code == 2 and "nope" in bad.output
    bad = CliRunner().invoke(app, ["fit", "--data", str(tmp_path), "--out", str(tmp_path / "d")])
    assert bad.exit_code == 2 and "frames.parquet" in bad.output


def test_torchrun_two_processes_match_one(mini, tmp_path):
    args = ["--config", "tiny", "--data", str(mini), "--max-steps", "2", "--device", "cpu", "--no-progress",
            "--set", "data.workers=0", "--set", "data.size=[48, 64]", "--set", "data.batch_size=2",
            "--set", "train.log_every=1", "--set", "aug.araug=0", "--set", "aug.cutout=0", "--set", "aug.randaug=0"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          "-m", "kbr.train", "fit", *args, "--out", str(tmp_path / "two")], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-3000:]
    cfg = tiny_cfg(**{"train.log_every": 1, "aug.araug": 0, "aug.cutout": 0, "aug.randaug": 0})
    one = fit(cfg, [mini], tmp_path / "one", device="cpu", max_steps=2, progress=False)
    log = [json.loads(x) for x in (tmp_path / "two" / "log.jsonl").read_text().splitlines()]
    first = next(r for r in log if "loss" in r)
    assert log[-1]["step"] == 2 or log[-2]["step"] == 2
    one_log = [json.loads(x) for x in (tmp_path / "one" / "log.jsonl").read_text().splitlines()]
    first_one = next(r for r in one_log if "loss" in r)
    assert 1 / 3 < first["loss"] / first_one["loss"] < 3  # same loss scale (different batches)
    cfg = load_config(tmp_path / "two" / "config.yaml")
    assert cfg.resolved["world_size"] == 2 and one["world_size"] == 1


def test_epoch_warmup_and_drop_follow_the_authors_schedule():
    """cfg/kbr/default.yaml: LinearLR(0.1, 4 epochs) then StepLR(40, 0.1): lr = 0.1 + 0.9 * min(e, 4) / 4."""
    spe = 10
    f = lr_lambda(warmup=0, total=60 * spe, drop_at=40 * spe, gamma=0.1, steps_per_epoch=spe, warmup_epochs=4,
                  warmup_start=0.1)
    for epoch in (0, 1, 2, 3, 4, 10, 39, 40, 59):
        expected = (0.1 + 0.9 * min(epoch, 4) / 4) * (0.1 if epoch >= 40 else 1.0)
        for step in (epoch * spe, epoch * spe + spe - 1):
            assert abs(f(step) - expected) < 1e-12, (epoch, step)


def test_kbr_config_is_the_papers():
    from kbr.train.schedule import param_groups

    kbr, pp = load_config("kbr"), load_config("kbr_pp")
    a, o = kbr.aug, kbr.optim
    assert (a.randaug, a.cutout) == (0.0, 0.0) and kbr.train.amp == "none"
    assert (o.warmup_epochs, o.warmup_start, o.epochs, o.drop_epoch, o.no_decay_norm_bias) == (4, 0.1, 60, 40, True)
    p = pp.aug
    assert p.randaug > 0 and p.cutout > 0 and pp.optim.encoder_lr_mult == 0.1

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.depth = torch.nn.Module()
            self.depth.encoder = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
            self.head = torch.nn.Linear(4, 2)

    groups = {g["name"]: g for g in param_groups(Net(), o)}
    assert set(groups) == {"depth_encoder", "depth_encoder_no_decay", "rest", "rest_no_decay"}
    assert all(p.ndim <= 1 for g in ("depth_encoder_no_decay", "rest_no_decay") for p in groups[g]["params"])
    assert groups["rest_no_decay"]["weight_decay"] == 0.0 and "weight_decay" not in groups["rest"]
    flat = param_groups(Net(), kbr.replace("optim", no_decay_norm_bias=False).optim)
    assert [g["name"] for g in flat] == ["depth_encoder", "rest"]
