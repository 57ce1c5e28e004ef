"""Issue 31: a run says what it will do and how it goes when nobody watches a terminal, and Ctrl-C or SIGTERM
(SLURM's pre-emption notice) saves ``last.pt`` so the same command resumes; issue 27: every config states the
per-dataset values it means, whatever the dataset is called."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from kbr.train.config import ConfigError, load_config, save_config
from kbr.train.loader import dataset_specs
from kbr.train.trainer import fit
from tests.helpers import tiny_cfg

ROOT = Path(__file__).resolve().parents[2]


def _depth_params(path: Path) -> torch.Tensor:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return torch.cat([v.flatten().float() for v in ck["model"]["depth"].values()])


def test_sigint_saves_the_step_and_the_same_command_resumes_exactly(mini, tmp_path):
    cfg = tiny_cfg()
    straight = fit(cfg, [mini], tmp_path / "straight", device="cpu", max_steps=6, progress=False)
    assert straight["interrupted"] is None

    def ctrl_c(step, rec):
        if step == 2:
            os.kill(os.getpid(), signal.SIGINT)  # a real signal, delivered to this (main) thread

    before = signal.getsignal(signal.SIGINT)  # Python's default_int_handler, or SIG_IGN under a background job
    first = fit(cfg, [mini], tmp_path / "run", device="cpu", max_steps=6, progress=False, on_step=ctrl_c)
    assert first["interrupted"] == "SIGINT" and first["steps"] == 3  # the step under way when it came is kept
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=False)["step"] == 3
    assert signal.getsignal(signal.SIGINT) is before  # the handler is put back
    second = fit(cfg, [mini], tmp_path / "run", device="cpu", max_steps=6, progress=False)
    assert second["resumed"] and second["steps"] == 6 and second["interrupted"] is None
    torch.testing.assert_close(_depth_params(tmp_path / "run" / "last.pt"),
                               _depth_params(tmp_path / "straight" / "last.pt"))


def test_sigterm_off_a_terminal_prints_progress_saves_and_exits_143(mini, tmp_path):
    save_config(tiny_cfg(), tmp_path / "cfg.yaml")
    cmd = [sys.executable, "-m", "kbr", "train", "fit", "--config", str(tmp_path / "cfg.yaml"), "--data", str(mini),
           "--out", str(tmp_path / "run"), "--device", "cpu", "--set", "optim.epochs=200"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    seen = []
    deadline = time.monotonic() + 300
    for line in proc.stdout:  # stdout is a pipe, not a terminal: plain lines, no progress bar
        seen.append(line.rstrip())
        if line.startswith("step 2/") or time.monotonic() > deadline:
            break
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    seen += out.splitlines()
    assert proc.returncode == 143, (seen, err)
    assert any(x.startswith("data mini: 48x64 (data.size), 8 samples an epoch (data.n_per_epoch.default)")
               for x in seen)
    assert any(x.startswith("schedule: 4 batches of 2 x 1 process(es) an epoch = 4 optimizer steps") for x in seen)
    assert any(x.startswith("this run: steps 1..800; validation and best.pt at each epoch's end (the first at step "
                            "4)") for x in seen)
    assert any(x.startswith("step 1/800 (epoch 1/200): loss ") and x.endswith(" left") for x in seen)
    step = torch.load(tmp_path / "run" / "last.pt", weights_only=False)["step"]
    assert f"SIGTERM: stopped at step {step} " in err and "run the same command to resume" in err
    assert "Traceback" not in err


# -- issue 27, bug 1: a config's per-dataset tables mean what they say ----------------------------------------------

NAMES = ("slowtv", "cribstv_demo", "cribstv_mytours", "kitti", "kitti_raw", "mannequin", "corridor")


def _resolved(cfg) -> dict:
    return {s.name: (s.size, s.n_per_epoch, s.k_max) for s in dataset_specs(cfg, [Path("/x") / n for n in NAMES])}


def test_tiny_is_64x96_and_50_steps_an_epoch_whatever_the_dataset_is_called():
    cfg, kbr = load_config("tiny"), load_config("kbr")
    for name, (size, n, k_max) in _resolved(cfg).items():
        assert (size, n, n // cfg.data.batch_size) == ((64, 96), 400, 50), name
        assert k_max == kbr.data.k_max and k_max["default"] == 5  # the authors' support gaps, as kbr's


@pytest.mark.parametrize("name", ["kbr", "kbr_pp", "fwd_pose", "fixed_supp", "fixed_k", "no_araug", "no_aug"])
def test_kbr_configs_per_dataset_values_are_the_authors(name):
    got = _resolved(load_config(name))  # cfg/kbr/default.yaml: max_len 30,000 SlowTV, else 15,000; KITTI 192x640
    assert got["slowtv"][:2] == ((384, 640), 30000)
    assert got["cribstv_demo"][:2] == got["cribstv_mytours"][:2] == got["mannequin"][:2] == ((384, 640), 15000)
    assert got["kitti"][:2] == got["kitti_raw"][:2] == ((192, 640), 15000)
    assert got["corridor"][:2] == ((384, 640), 15000)


def test_a_table_in_a_config_replaces_its_bases_table(tmp_path):
    (tmp_path / "mine.yaml").write_text("base: kbr\ndata:\n  n_per_epoch: {default: 100}\n")
    cfg = load_config(tmp_path / "mine.yaml")
    assert cfg.data.n_per_epoch == {"default": 100} and cfg.data.sizes == load_config("kbr").data.sizes
    assert load_config("kbr", ["data.n_per_epoch.slowtv=5"]).data.n_per_epoch["slowtv"] == 5  # one entry: merged
    (tmp_path / "bad.yaml").write_text("base: kbr\ndata:\n  n_per_epoch: {slowtv: 100}\n")
    with pytest.raises(ConfigError, match="data.n_per_epoch needs a 'default' entry"):
        load_config(tmp_path / "bad.yaml")
