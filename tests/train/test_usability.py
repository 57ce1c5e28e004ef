"""What a new user sees: one-line errors (exit 2) for bad data and bad overrides, a schedule that --max-steps
never changes, a rerun of a finished run that says so, a small best.pt that predicts, epochs counted 1-based."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from kbr.train.config import load_config, save_config
from kbr.train.runlog import RunLog
from kbr.train.trainer import fit
from tests.helpers import make_dataset, one_error_line, tiny_cfg, train_cli

TINY = ["--device", "cpu", "--no-progress"]




def _params(path: Path) -> torch.Tensor:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return torch.cat([v.flatten().float() for v in ck["model"]["depth"].values()])


@pytest.fixture(scope="module")
def done(mini, tmp_path_factory) -> tuple[Path, Path]:
    """(a run of tiny_cfg stopped by --max-steps 4, the config file it was trained from)."""
    root = tmp_path_factory.mktemp("done")
    save_config(tiny_cfg(), root / "tiny.yaml")
    fit(load_config(root / "tiny.yaml"), [mini], root / "run", device="cpu", max_steps=4, progress=False)
    return root / "run", root / "tiny.yaml"


# -- item 2: an index without train frames --------------------------------------------------------------------


def test_no_train_frames_names_the_cause(tmp_path):
    data = make_dataset(tmp_path, "short", videos=1, segments=1, per_segment=12, val_last=4, gap=8)
    msg = one_error_line(train_cli("--config", "tiny", "--data", data, "--out", tmp_path / "r", *TINY))
    assert msg == (f"error: no train frames in {data} (every frame is val or gap): curate with a smaller "
                   "--split-gap, less --trim-s or more --keep")
    assert not (tmp_path / "r").exists()


def test_train_frames_without_supports_keep_the_support_message(tmp_path):
    data = make_dataset(tmp_path, "holes", videos=1, segments=1, per_segment=12, val_last=0, gap=0,
                        missing=(1, 3, 5, 7, 9, 11))
    msg = one_error_line(train_cli("--config", "tiny", "--data", data, "--out", tmp_path / "r", *TINY))
    assert "no train frame has both its ±1 support frames" in msg


def test_index_tables_of_two_builds_are_refused(tmp_path):
    import pyarrow.parquet as pq

    from kbr.curate.index import GENERATION

    data = make_dataset(tmp_path, "pair", videos=1, segments=1)
    frames = pq.read_table(data / "index" / "frames.parquet")
    for name, build in (("frames", b"build-2"), ("videos", b"build-1")):  # killed between one build's renames
        pq.write_table(frames.replace_schema_metadata({GENERATION: build}), data / "index" / f"{name}.parquet")
    msg = one_error_line(train_cli("--config", "tiny", "--data", data, "--out", tmp_path / "r", *TINY))
    assert msg == (f"error: {data / 'index'}: videos.parquet, frames.parquet come from different index builds (a run "
                   "was killed while renaming them): run `kbr curate index` to rebuild them")
    pq.write_table(frames.replace_schema_metadata({GENERATION: b"build-1"}), data / "index" / "frames.parquet")
    assert fit(tiny_cfg(), [data], tmp_path / "ok", device="cpu", max_steps=1, progress=False)["steps"] == 1


# -- item 5: overrides checked against the typed sections -------------------------------------------------------


@pytest.mark.parametrize("override, message", [
    ("optim.lr=abc", "error: override optim.lr=abc: optim.lr must be a number, got 'abc'"),
    ("data.batch_size=2.5", "error: override data.batch_size=2.5: data.batch_size must be an integer, got 2.5"),
    ("optim.lrr=1", "error: override optim.lrr=1: unknown key optim.lrr: did you mean optim.lr?"),
    ("data.size=[64]", "error: override data.size=[64]: data.size must be a list of 2 integers, got [64]"),
    ("train.amp=fp32", "error: override train.amp=fp32: train.amp must be one of bf16, fp16, none, got 'fp32'"),
    ("data.batch_size=0", "error: override data.batch_size=0: data.batch_size must be >= 1, got 0"),
])
def test_bad_override_is_one_line(mini, tmp_path, override, message):
    r = train_cli("--config", "tiny", "--data", mini, "--out", tmp_path / "r", "--set", override, *TINY)
    assert one_error_line(r) == message
    assert not (tmp_path / "r").exists()


def test_unknown_encoder_names_the_closest_timm_models(mini, tmp_path):
    r = train_cli("--config", "tiny", "--data", mini, "--out", tmp_path / "r", "--set",
                   "model.depth.encoder=resnet999", *TINY)
    msg = one_error_line(r)
    assert msg.startswith("error: model.depth.encoder=resnet999: unknown timm model (closest: resnet")
    assert not (tmp_path / "r").exists()


# -- item 6: --max-steps stops, the config sets the schedule; a finished run says so -----------------------------


def test_stopping_early_and_resuming_is_the_uninterrupted_run(mini, done, tmp_path):
    run, cfg_file = done
    cfg = load_config(cfg_file)
    first = fit(cfg, [mini], tmp_path / "r", device="cpu", max_steps=2, progress=False)
    assert first["steps"] == 2 and first["total_steps"] == 24  # tiny_cfg: 4 steps an epoch, 6 epochs
    second = fit(cfg, [mini], tmp_path / "r", device="cpu", max_steps=4, progress=False)
    assert second["resumed"] and second["steps"] == 4
    torch.testing.assert_close(_params(tmp_path / "r" / "last.pt"), _params(run / "last.pt"))
    for path in (run, tmp_path / "r"):
        resolved = load_config(path / "config.yaml").resolved
        assert (resolved["total_steps"], resolved["drop_at"], resolved["stop_at"]) == (24, 16, 4)


def test_rerunning_a_finished_run_says_so(mini, done):
    run, cfg_file = done
    log = (run / "log.jsonl").read_text()
    r = train_cli("--config", cfg_file, "--data", mini, "--out", run, "--max-steps", "4", *TINY)
    assert r.exit_code == 0, r.output
    assert f"{run}: already finished at step 4" in r.output and "nan" not in r.output
    assert (run / "log.jsonl").read_text() == log


def test_resuming_with_another_schedule_is_refused(mini, done):
    run, cfg_file = done
    r = train_cli("--config", cfg_file, "--data", mini, "--out", run, "--set", "optim.epochs=3", *TINY)
    msg = one_error_line(r)
    assert "resuming with another optimiser or schedule (optim.epochs: 6 -> 3)" in msg and "--no-resume" in msg
    r = train_cli("--config", cfg_file, "--data", mini, "--out", run, "--set", "data.batch_size=1", *TINY)
    msg = one_error_line(r)  # the same optim section, another batch size: another schedule
    assert "the run's LR schedule is 24 steps (drop at 16) but this config makes it 48" in msg


@pytest.mark.parametrize("override, change", [("optim.lr=1e-3", "optim.lr: 0.0003 -> 0.001"),
                                              ("optim.warmup_steps=5", "optim.warmup_steps: 2 -> 5")])
def test_resuming_with_another_learning_rate_or_warm_up_is_refused(mini, done, override, change):
    # issue 27: the base LRs come back from the checkpoint, so a changed lr was ignored without a word
    run, cfg_file = done
    msg = one_error_line(train_cli("--config", cfg_file, "--data", mini, "--out", run, "--set", override, *TINY))
    assert f"resuming with another optimiser or schedule ({change})" in msg


# -- item 7: best.pt holds what prediction needs ---------------------------------------------------------------


def test_best_is_small_and_predicts(mini, done, tmp_path):
    from kbr.cli import app

    run, _ = done
    best, last = run / "best.pt", run / "last.pt"
    assert best.stat().st_size < last.stat().st_size / 4
    ck = torch.load(best, map_location="cpu", weights_only=False)
    assert ck["kbr_format"] and ck["kind"] == "weights" and set(ck["model"]) == {"depth"}
    assert "optimizer" not in ck and "rng" not in ck
    r = CliRunner().invoke(app, ["eval", "predict", str(best), str(mini / "frames" / "mini_v0" / "0000"),
                                 "--out", str(tmp_path / "preds.npz"), "--size", "48x64", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    with np.load(tmp_path / "preds.npz") as z:
        assert z["pred"].shape == (12, 48, 64) and np.isfinite(z["pred"]).all()


# -- item 9: epochs are 1-based everywhere -----------------------------------------------------------------------


def test_epochs_count_the_same_in_log_bar_and_summary(mini, done, tmp_path):
    run, _ = done
    recs = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert {r["epoch"] for r in recs} == {1}  # steps 1-4 are epoch 1 of 6, and so is its validation
    assert any("val_loss" in r for r in recs)
    log = RunLog(None, total=24, done=4, progress=True, epochs=6, terminal=True)
    log.step({"step": 5, "epoch": 2, "loss": 0.1, "samples_per_s": 1.0}, every=10)
    info = log.bar.tasks[0].fields["info"]
    log.close()
    assert info.startswith("epoch 2/6 ")
    lines = RunLog(None, total=24, done=4, progress=True, epochs=6, terminal=False)  # a log file, SLURM: lines
    assert lines.bar is None and lines.progress_line({"step": 5, "epoch": 2, "loss": 0.1, "samples_per_s": 1.0}) \
        .startswith("step 5/24 (epoch 2/6): loss 0.1000, 1.0 samples/s, ")
    r = train_cli("--config", "tiny", "--data", mini, "--out", tmp_path / "c", "--max-steps", "1", *TINY,
                   "--set", "data.workers=0", "--set", "data.size=[48, 64]", "--set", "data.batch_size=2")
    assert r.exit_code == 0, r.output
    assert "epoch" in r.output and "1/6" in r.output  # 200 steps an epoch: step 1 is in epoch 1 of 6
