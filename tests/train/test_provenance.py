"""A run knows what made it: a resume on other data is refused by name, and ``config.yaml``, ``last.pt`` and
``best.pt`` record the data (absolute path, index build, counts, a fingerprint of its rows), the code (kbr version,
git commit), the config name, the command line, and the torch/timm/CUDA versions, device and world size."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
import yaml

from kbr.train.checkpoints import load_checkpoint
from kbr.train.config import load_config, save_config
from kbr.train.trainer import fit
from tests.helpers import make_dataset, one_error_line, tiny_cfg, train_cli

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--device", "cpu", "--no-progress"]




@pytest.fixture(scope="module")
def corridor(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(a 4-step run on `corridor`, the config file it was trained from, the data)."""
    root = tmp_path_factory.mktemp("prov")
    data = make_dataset(root / "data", "corridor")
    save_config(tiny_cfg(), root / "tiny.yaml")
    fit(load_config(root / "tiny.yaml"), [data], root / "run", device="cpu", max_steps=4, progress=False)
    return root / "run", root / "tiny.yaml", data


def _copy(run: Path, to: Path) -> Path:
    shutil.copytree(run, to)
    return to


def _files(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}


# -- item 1: a resume on other data is refused, naming what changed --------------------------------------------


def test_a_resume_on_other_data_is_refused_and_leaves_the_run_alone(corridor, tmp_path):
    run, cfg_file, data = corridor
    hikes = make_dataset(tmp_path / "data", "myhikes")
    copy = _copy(run, tmp_path / "copy")
    before = _files(copy)
    msg = one_error_line(train_cli("--config", cfg_file, "--data", hikes, "--out", copy, "--max-steps", 6, *TINY))
    assert msg.startswith(f"error: {copy / 'last.pt'}: resuming on other data (--data 1: {data.resolve()} -> "
                          f"{hikes.resolve()})"), msg
    assert f"--init {copy / 'last.pt'}" in msg and "--no-resume" not in msg
    assert _files(copy) == before  # config.yaml, log.jsonl, last.pt and best.pt untouched


def test_a_resume_on_a_changed_index_is_refused_and_a_moved_one_goes_on(corridor, tmp_path):
    run, cfg_file, data = corridor
    changed = tmp_path / "changed" / "corridor"
    shutil.copytree(data, changed)
    frames = pq.read_table(changed / "index" / "frames.parquet")
    pq.write_table(frames.slice(0, frames.num_rows - 1), changed / "index" / "frames.parquet")  # one frame less
    msg = one_error_line(train_cli("--config", cfg_file, "--data", changed, "--out", _copy(run, tmp_path / "a"),
                                     "--max-steps", 6, *TINY))
    assert re.search(rf"--data 1 \({re.escape(str(changed.resolve()))}\): its index changed \(48 frames of 2 "
                     r"videos, rows [0-9a-f]{12} -> 47 frames of 2 videos, rows [0-9a-f]{12}\)", msg), msg
    moved = tmp_path / "moved" / "corridor"  # the same index in another place: the same data
    shutil.copytree(data, moved)
    r = train_cli("--config", cfg_file, "--data", moved, "--out", _copy(run, tmp_path / "b"), "--max-steps", 5, *TINY)
    assert r.exit_code == 0, r.output
    assert load_config(tmp_path / "b" / "config.yaml").resolved["data"][0]["path"] == str(moved.resolve())


# -- item 2: what config.yaml and the checkpoints record -------------------------------------------------------


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def test_the_run_records_its_data_code_command_and_machine(tmp_path):
    from kbr import __version__
    from kbr.curate.index import write_index

    data = make_dataset(tmp_path / "data", "walks")  # re-indexed as `kbr curate index` writes: with a build id
    build = write_index(data / "index", {"frames": pq.read_table(data / "index" / "frames.parquet")})
    save_config(tiny_cfg(), tmp_path / "tiny.yaml")
    cmd = [sys.executable, "-m", "kbr", "train", "fit", "--config", "tiny.yaml", "--data", "data/walks", "--out",
           "run", "--max-steps", "1", *TINY]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    resolved = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["resolved"]
    (rec,) = resolved["data"]
    assert rec["path"] == str(data.resolve()) and rec["name"] == "walks" and rec["index_build"] == build
    assert (rec["frames"], rec["videos"], rec["train_frames"], rec["val_frames"]) == (48, 2, 38, 8)
    assert re.fullmatch("[0-9a-f]{64}", rec["fingerprint"])
    (session,) = resolved["sessions"]
    assert session["config"] == "tiny.yaml" and session["cwd"] == str(tmp_path)
    assert session["command"] == (f"{sys.executable} -m kbr train fit --config tiny.yaml --data data/walks --out run "
                                  "--max-steps 1 --device cpu --no-progress")
    assert (session["from_step"], session["stop_at"]) == (0, 1)
    assert session["kbr"] == __version__ and session["git"]["commit"] == _git("rev-parse", "HEAD")
    assert session["git"]["dirty"] == bool(_git("status", "--porcelain", "--untracked-files=no"))
    import timm

    assert (session["torch"], session["timm"], session["cuda"]) == (torch.__version__, timm.__version__,
                                                                    torch.version.cuda)
    assert (session["device"], session["world_size"]) == ("cpu", 1) and session["python"] == sys.version.split()[0]
    last = load_checkpoint(tmp_path / "run" / "last.pt")  # weights_only=True with the RNG states' allow-list
    assert last["provenance"] == {"data": resolved["data"], "sessions": resolved["sessions"]}
    json.dumps(last["provenance"])  # plain values only


def test_a_resume_adds_a_session_and_keeps_the_data_record(corridor, tmp_path):
    run, cfg_file, data = corridor
    copy = _copy(run, tmp_path / "copy")
    first = load_config(copy / "config.yaml").resolved
    fit(load_config(cfg_file), [data], copy, device="cpu", max_steps=5, progress=False, config_name="tiny.yaml")
    now = load_config(copy / "config.yaml").resolved
    assert now["data"] == first["data"]
    assert [(s["from_step"], s["stop_at"], s["config"]) for s in now["sessions"]] == [(0, 4, None),
                                                                                     (4, 5, "tiny.yaml")]
    best = torch.load(copy / "best.pt", map_location="cpu", weights_only=True)  # best.pt (step 4) keeps its own
    assert tuple(best["provenance"]["data"]) == tuple(first["data"]) and len(best["provenance"]["sessions"]) == 1
