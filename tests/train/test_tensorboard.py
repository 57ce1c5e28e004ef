"""TensorBoard (issue 15): a run writes ``RUN/tb`` with every logged number and an image panel; without the
tensorboard package it trains all the same and says so once."""

from __future__ import annotations

import json
import sys

import pytest
import torch

from kbr.train.runlog import LABEL_H, MIN_TILE_W, colourise, panel
from kbr.train.trainer import fit
from tests.helpers import tiny_cfg


def _events(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    return acc


def test_run_writes_scalars_val_and_panels(mini, tmp_path):
    run = tmp_path / "run"
    fit(tiny_cfg(**{"train.tb_images_every": 2}), [mini], run, device="cpu", max_steps=4, progress=False)
    acc = _events(run / "tb")
    tags = acc.Tags()
    for key in ("loss", "photo", "smooth", "automask", "lr", "fx", "fy", "cx", "cy", "samples_per_s", "data_wait"):
        assert f"train/{key}" in tags["scalars"], (key, tags["scalars"])
    assert [e.step for e in acc.Scalars("train/loss")] == [1, 2, 3, 4]  # log_every 1
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    first = next(r for r in log if "loss" in r)
    assert acc.Scalars("train/loss")[0].value == pytest.approx(first["loss"], rel=1e-6)
    assert all(0 <= e.value <= 1 for e in acc.Scalars("train/data_wait"))
    assert 0 < acc.Scalars("train/cx")[0].value < 1
    assert "val/loss" in tags["scalars"] and f"val/{mini.name}" in tags["scalars"]
    images = acc.Images("panel")
    assert [e.step for e in images] == [1, 2, 4]  # the first step, then every 2nd
    h, w = tiny_cfg().data.size
    s = -(-MIN_TILE_W // w)  # 48x64 views: enlarged 5x, captioned
    assert (images[0].height, images[0].width) == (2 * (LABEL_H + s * h), 2 * s * w)


def test_without_tensorboard_training_runs_and_says_so_once(mini, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # as if the package were not installed
    s = fit(tiny_cfg(), [mini], tmp_path / "r", device="cpu", max_steps=2, progress=False)
    assert s["steps"] == 2 and (tmp_path / "r" / "log.jsonl").is_file()
    assert not (tmp_path / "r" / "tb").exists()
    err = capsys.readouterr().err
    assert err.count("TensorBoard logging is off") == 1


def test_panel_layout_and_colours():
    h, w = 6, 8
    disp = torch.linspace(0, 1, w).expand(1, h, w)
    cap = {"target": torch.zeros(3, h, w), "disp": disp, "warped": torch.ones(3, h, w),
           "automask": torch.zeros(1, h, w, dtype=torch.bool)}
    p = panel(cap)
    s, L = -(-MIN_TILE_W // w), LABEL_H  # 8 wide: enlarged 40x to 320, each tile under a caption
    H, W = L + s * h, s * w
    assert p.shape == (3, 2 * H, 2 * W) and p.min() >= 0 and p.max() <= 1
    assert p[:, L:H, :W].max() == 0 and p[:, H + L:, :W].min() == 1 and p[:, H + L:, W:].max() == 0  # the tiles
    assert all(p[:, y:y + L, x:x + W].max() > 0.5 for y in (0, H) for x in (0, W))  # every caption has its text
    torch.testing.assert_close(p[:, L:H:s, W::s], colourise(disp))  # the disparity tile, enlarged by repeats
    brightness = colourise(disp).sum(0)[0]
    assert (brightness[1:] >= brightness[:-1] - 1e-6).all() and brightness[-1] > brightness[0] + 1  # near: bright
