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
    ck = load_checkpoint(run / "best.pt")
    return ck["step"], ck["score"], torch.cat([v.flatten().float() for v in ck["model"]["depth"].values()])


# tiny_cfg: 4 steps an epoch, so the schedule validates at steps 4, 8, 12, ...; 10 and 2 are no validation points
@pytest.mark.parametrize(("val", "first", "stop"), [("val frames", 10, 20), ("no val frames", 2, 6)])
def test_a_chunked_run_validates_and_keeps_best_where_the_straight_run_does(mini, tmp_path, val, first, stop):
    data = mini if val == "val frames" else make_dataset(tmp_path, "noval", val_last=0, gap=0)
    cfg = tiny_cfg()
    fit(cfg, [data], tmp_path / "straight", device="cpu", max_steps=stop, progress=False)
    fit(cfg, [data], tmp_path / "chunked", device="cpu", max_steps=first, progress=False)
    chunk = _val_steps(tmp_path / "chunked")
    assert [s for s, _ in chunk] == list(range(4, first + 1, 4))  # no validation at the stop: last.pt only
    assert (tmp_path / "chunked" / "best.pt").exists() == (first >= 4)
    fit(cfg, [data], tmp_path / "chunked", device="cpu", max_steps=stop, progress=False)
    straight, chunked = _val_steps(tmp_path / "straight"), _val_steps(tmp_path / "chunked")
    assert [s for s, _ in straight] == list(range(4, stop + 1, 4))
    assert chunked == straight  # the same points and the same scores (the epoch's mean train loss without val)
    a, b = _best(tmp_path / "straight"), _best(tmp_path / "chunked")
    assert a[:2] == b[:2]
    torch.testing.assert_close(a[2], b[2], rtol=0, atol=0)
    assert load_checkpoint(tmp_path / "chunked" / "last.pt")["step"] == stop
