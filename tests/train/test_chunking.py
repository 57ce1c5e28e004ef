"""Validation points are the schedule's alone: a run stopped by ``--max-steps`` and resumed validates where the
straight run does, so both keep the same ``best.pt`` (also when the score is the epoch's train loss)."""

import json
from pathlib import Path

import pytest
import torch

from kbr.train.checkpoints import load_checkpoint
from kbr.train.trainer import fit
from tests.helpers import make_dataset, tiny_cfg


def _val_steps(run: Path) -> list[tuple[int, float]]:
    recs = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    return [(r["step"], r["val_loss"]) for r in recs if "val_loss" in r]


def _best(run: Path) -> tuple[int, float, torch.Tensor]:
    ck = torch.load(run / "best.pt", map_location="cpu", weights_only=True)
    return ck["step"], ck["score"], torch.cat([v.flatten().float() for v in ck["model"]["depth"].values()])


@pytest.mark.parametrize("val", ["val frames", "no val frames"])
def test_a_chunked_run_validates_and_keeps_best_where_the_straight_run_does(mini, tmp_path, val):
    data = mini if val == "val frames" else make_dataset(tmp_path, "noval", val_last=0, gap=0)
    cfg = tiny_cfg()  # 4 steps an epoch: the schedule validates at steps 4, 8, ...
    fit(cfg, [data], tmp_path / "straight", device="cpu", max_steps=6, progress=False)
    first = fit(cfg, [data], tmp_path / "chunked", device="cpu", max_steps=2, progress=False)
    assert first["steps"] == 2 and not (tmp_path / "chunked" / "best.pt").exists()  # step 2 is no validation point
    fit(cfg, [data], tmp_path / "chunked", device="cpu", max_steps=6, progress=False)
    straight, chunked = _val_steps(tmp_path / "straight"), _val_steps(tmp_path / "chunked")
    assert [s for s, _ in straight] == [4]  # --max-steps 6 stops mid-epoch: last.pt only
    assert chunked == straight  # the same points and the same scores (the epoch's mean train loss without val)
    a, b = _best(tmp_path / "straight"), _best(tmp_path / "chunked")
    assert a[:2] == b[:2] and a[0] == 4
    torch.testing.assert_close(a[2], b[2], rtol=0, atol=0)
    last = load_checkpoint(tmp_path / "chunked" / "last.pt")
    assert last["step"] == 6
