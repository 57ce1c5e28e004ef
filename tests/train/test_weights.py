"""Starting weights (issue 26): files, folders and a hub cache written here with planted values, the offline error,
and ``--init`` from our checkpoints and from the KBR authors' Lightning layout (their pose net included)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
st = pytest.importorskip("safetensors.torch")

from kbr.train.checkpoints import load_checkpoint, ours_to_lightning  # noqa: E402
from kbr.train.config import ConfigError, DepthConfig, PoseConfig  # noqa: E402
from kbr.train.models.factory import build_depth_net, build_pose_net, create_depth_net, create_pose_net  # noqa: E402
from kbr.train.models.weights import sha256  # noqa: E402
from kbr.train.trainer import fit  # noqa: E402
from tests.helpers import REPO, tiny_cfg  # noqa: E402

ENC = "resnet10t"
PLANT, STEM = 0.0123, 0.5  # a block's conv and the 3-channel stem
STILL = {"optim.lr": 1e-12}  # a step that leaves the weights as loaded


def released(path: Path) -> Path:
    """A resnet10t classifier state dict, as released, with planted values; saved by suffix (.safetensors/.pth)."""
    sd = timm.create_model(ENC).state_dict()
    sd["layer1.0.conv1.weight"].fill_(PLANT)
    sd["conv1.0.weight"].fill_(STEM)
    path.parent.mkdir(parents=True, exist_ok=True)
    st.save_file(sd, str(path)) if path.suffix == ".safetensors" else torch.save(sd, path)
    return path


def model_folder(path: Path) -> Path:
    """A timm / HF model folder: config.json (the architecture and its pretrained_cfg) and model.safetensors."""
    released(path / "model.safetensors")
    (path / "config.json").write_text(json.dumps({"architecture": ENC, "num_classes": 1000, "pretrained_cfg": {
        "num_classes": 1000, "input_size": [3, 176, 176]}}))
    return path


def planted(encoder: torch.nn.Module, in_chans: int = 3) -> bool:
    sd = encoder.state_dict()
    stem = sd["conv1.0.weight"]
    # timm's adapt_input_conv for 6 channels: the 3-channel kernel repeated, scaled by 3/6
    return (stem.shape[1] == in_chans and torch.allclose(stem, torch.full_like(stem, STEM * 3 / in_chans))
            and bool((sd["layer1.0.conv1.weight"] == PLANT).all()))


@pytest.mark.parametrize("kind", ["safetensors", "pth", "folder"])
def test_nets_start_from_a_file_or_folder(tmp_path, kind):
    src = model_folder(tmp_path / "m") if kind == "folder" else released(tmp_path / f"w.{kind}")
    depth = build_depth_net(DepthConfig(encoder=ENC, pretrained=str(src)))
    pose = build_pose_net(PoseConfig(encoder=ENC, pretrained=str(src), head="linear"))
    assert planted(depth.encoder) and planted(pose.encoder, in_chans=6)
    assert not planted(build_depth_net(DepthConfig(encoder=ENC, pretrained=str(src)), pretrained=False).encoder)


def hf_cache(root: Path, repo: str = f"timm/{ENC}.c3_in1k") -> Path:
    """A Hugging Face hub cache holding ``repo``'s model.safetensors (planted), as hf_hub_download lays it out."""
    snap = root / "hub" / f"models--{repo.replace('/', '--')}" / "snapshots" / ("0" * 40)
    released(snap / "model.safetensors")
    (root / "hub" / f"models--{repo.replace('/', '--')}" / "refs").mkdir(parents=True)
    (root / "hub" / f"models--{repo.replace('/', '--')}" / "refs" / "main").write_text("0" * 40)
    return snap / "model.safetensors"


def test_true_and_a_tag_come_from_the_cache_and_are_recorded(tmp_path, mini, monkeypatch, capsys):
    from huggingface_hub import constants

    file = hf_cache(tmp_path / "hf")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf" / "hub"))
    cfg = tiny_cfg(**STILL, **{"model.depth.pretrained": "true", "model.pose.pretrained": f"{ENC}.c3_in1k"})
    fit(cfg, [mini], tmp_path / "run", device="cpu", max_steps=1, progress=False)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["model"]["depth"]["encoder.layer1.0.conv1.weight"].sub(PLANT).abs().max() < 1e-6
    assert ck["model"]["pose"]["encoder.conv1.0.weight"].sub(STEM / 2).abs().max() < 1e-6
    weights = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["resolved"]["weights"]
    assert weights["depth"] == {"pretrained": True, "weights": f"{ENC}.c3_in1k", "file": str(file),
                                "sha256": sha256(file)}
    assert weights["pose"]["pretrained"] == f"{ENC}.c3_in1k" and weights["pose"]["sha256"] == sha256(file)
    # a resume never needs the source again: the cache is gone, the run goes on and keeps its record
    file.unlink()
    fit(cfg, [mini], tmp_path / "run", device="cpu", max_steps=2, progress=False)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 2
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["resolved"]["weights"] == weights


def kbr_cli(*args, env=None, timeout=300):
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "kbr", *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})
    return proc, time.perf_counter() - t0


def test_offline_without_a_cache_stops_before_the_data(tmp_path, mini):
    # frames.parquet is garbage: a run that read its data would fail on it, not on the weights
    (tmp_path / "data" / "index").mkdir(parents=True)
    (tmp_path / "data" / "index" / "frames.parquet").write_bytes(b"not parquet")
    env = {"HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "empty_hf"), "TORCH_HOME": str(tmp_path / "torch")}
    proc, seconds = kbr_cli("train", "fit", "--config", "tiny", "--data", tmp_path / "data", "--out", tmp_path / "r",
                            "--set", "model.depth.pretrained=true", env=env)
    err = proc.stderr.strip()
    print(f"offline, no cache: exit {proc.returncode} in {seconds:.1f} s: {err}")
    assert proc.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("error: model.depth.pretrained=true: the resnet10t.c3_in1k weights")
    assert str(tmp_path / "empty_hf") in err and "HF_HUB_OFFLINE" in err
    assert "fill the cache" in err and "model.depth.pretrained=/path/to/model.safetensors" in err
    assert "model.depth.pretrained=false" in err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("value, message", [
    ("/nope/w.safetensors", "model.depth.pretrained=/nope/w.safetensors: no such file or folder"),
    (f"{ENC}.bogus", f"model.depth.pretrained={ENC}.bogus: timm has no such weights ({ENC} has: c3_in1k)"),
    ("convnext_base.fb_in1k", "model.depth.pretrained=convnext_base.fb_in1k: weights of convnext_base, but the "
                              f"encoder is {ENC}"),
])
def test_a_bad_source_is_one_line_naming_the_key(tmp_path, mini, value, message):
    with pytest.raises(ConfigError, match="^" + message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        fit(tiny_cfg(**{"model.depth.pretrained": value}), [mini], tmp_path / "r", device="cpu", max_steps=1,
            progress=False)


def authors_ckpt(path: Path, seed: int = 0, pose: bool = True) -> tuple[dict, dict]:
    """A checkpoint in the authors' Lightning layout (src/networks/pose.py for the pose net), random weights.

    Returns our depth and pose state dicts it was written from.
    """
    torch.manual_seed(seed)
    depth = create_depth_net(ENC, "dispnet").state_dict()
    posenet = create_pose_net(ENC, head="conv").state_dict()
    state = dict(ours_to_lightning(depth))
    if pose:
        for k, v in posenet.items():
            head, _, rest = k.partition(".")
            if head in ("encoder", "squeeze"):
                state[f"nets.pose.{k}"] = v
                continue
            idx, _, param = rest.partition(".")
            name = {"pose": "pose", "focal": "focal", "centre": "offset"}[head]
            layer = {"0": "0.0", "2": "1.0", "4": "2"}[idx]
            if head == "pose" and idx == "4":  # their 12 outputs: 2 pose slots, the first is used
                v = torch.cat([v, torch.randn_like(v)])
            state[f"nets.pose.decoders.{name}.{layer}.{param}"] = v
    hp = {"cfg": {"net": {"depth": {"enc_name": ENC, "pretrained": True, "dec_name": "monodepth",
                                    "out_scales": [0, 1, 2, 3]},
                          "pose": {"enc_name": ENC, "pretrained": True, "learn_K": True}}}}
    torch.save({"state_dict": state, "hyper_parameters": hp, "epoch": 59}, path)
    return depth, posenet


def same(a: dict, b: dict, prefix: str = "") -> bool:
    return all(torch.allclose(a[prefix + k], v, atol=1e-7) for k, v in b.items() if v.is_floating_point()
               and "running" not in k)


def test_init_loads_the_authors_pose_net_without_the_hub(tmp_path, mini, capsys):
    depth, pose = authors_ckpt(tmp_path / "kbr.ckpt")
    # pretrained=true on both nets with the hub offline and no cache: --init fills both, so nothing is fetched
    cfg = tiny_cfg(**STILL, **{"model.pose.head": "conv", "model.depth.pretrained": "true",
                               "model.pose.pretrained": "true"})
    fit(cfg, [mini], tmp_path / "run", device="cpu", max_steps=1, progress=False, init=tmp_path / "kbr.ckpt")
    out = capsys.readouterr().out
    assert (f"init: from {tmp_path / 'kbr.ckpt'} (the KBR authors' Lightning checkpoint): depth net; pose net "
            "(encoder, squeeze, pose head, focal head, principal-point head)") in out
    assert "init: fresh: optimizer, LR schedule, step count" in out
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert same(ck["model"]["depth"], depth) and same(ck["model"]["pose"], pose)
    weights = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["resolved"]["weights"]
    assert weights["pose"] == {"init": str(tmp_path / "kbr.ckpt"), "kind": "lightning",
                               "sha256": sha256(tmp_path / "kbr.ckpt")}
    # our own last.pt: both nets again
    fit(cfg, [mini], tmp_path / "again", device="cpu", max_steps=1, progress=False, init=tmp_path / "run" / "last.pt")
    again = load_checkpoint(tmp_path / "again" / "last.pt")
    assert same(again["model"]["pose"], ck["model"]["pose"]) and again["step"] == 1
    assert "(a kbr checkpoint): depth net; pose net (encoder" in capsys.readouterr().out


def test_init_says_which_nets_start_fresh(tmp_path, mini, capsys):
    authors_ckpt(tmp_path / "depth_only.ckpt", pose=False)
    fit(tiny_cfg(**STILL), [mini], tmp_path / "a", device="cpu", max_steps=1, progress=False,
        init=tmp_path / "depth_only.ckpt")
    assert ("init: fresh: pose net (the checkpoint has none; from model.pose.pretrained=False), optimizer"
            in capsys.readouterr().out)
    # the authors' conv heads do not fit tiny's linear ones: the pose net starts fresh, and says why
    authors_ckpt(tmp_path / "kbr.ckpt")
    fit(tiny_cfg(**STILL), [mini], tmp_path / "b", device="cpu", max_steps=4, progress=False,  # an epoch: best.pt
        init=tmp_path / "kbr.ckpt")
    assert (f"pose net (the checkpoint's is {ENC} with conv heads, the config's {ENC} with linear heads"
            in capsys.readouterr().out)
    # best.pt holds the depth net only
    fit(tiny_cfg(**STILL), [mini], tmp_path / "c", device="cpu", max_steps=1, progress=False,
        init=tmp_path / "b" / "best.pt")
    assert "(a kbr checkpoint): depth net\n" in capsys.readouterr().out


def test_init_nets_picks_which_nets_the_checkpoint_fills(tmp_path, mini, capsys):
    """--init-nets depth: the depth net from the checkpoint, the pose net fresh (what the learning check measured
    for a pose net trained on another scene's motion, issue 26); --init-nets pose: the reverse."""
    fit(tiny_cfg(**STILL), [mini], tmp_path / "a", device="cpu", max_steps=1, progress=False)
    src = load_checkpoint(tmp_path / "a" / "last.pt")["model"]
    torch.manual_seed(123)  # fresh nets that differ from run a's
    fit(tiny_cfg(**STILL, seed=5), [mini], tmp_path / "d", device="cpu", max_steps=1, progress=False,
        init=tmp_path / "a" / "last.pt", init_nets=("depth",))
    out = capsys.readouterr().out
    assert f"init: from {tmp_path / 'a' / 'last.pt'} (a kbr checkpoint): depth net\n" in out
    assert "init: fresh: pose net (not in --init-nets; from model.pose.pretrained=False), optimizer" in out
    d = load_checkpoint(tmp_path / "d" / "last.pt")["model"]
    assert same(d["depth"], src["depth"]) and not same(d["pose"], src["pose"])
    weights = yaml.safe_load((tmp_path / "d" / "config.yaml").read_text())["resolved"]["weights"]
    assert weights["pose"] == {"pretrained": False} and weights["depth"]["init"] == str(tmp_path / "a" / "last.pt")

    fit(tiny_cfg(**STILL, seed=5), [mini], tmp_path / "p", device="cpu", max_steps=1, progress=False,
        init=tmp_path / "a" / "last.pt", init_nets=("pose",))
    assert "init: fresh: depth net (not in --init-nets; from model.depth.pretrained=False)" in capsys.readouterr().out
    p = load_checkpoint(tmp_path / "p" / "last.pt")["model"]
    assert same(p["pose"], src["pose"]) and not same(p["depth"], src["depth"])


def test_init_nets_names_the_choices(tmp_path, mini):
    from typer.testing import CliRunner

    from kbr.train.cli import app

    fit(tiny_cfg(**STILL), [mini], tmp_path / "a", device="cpu", max_steps=1, progress=False)
    r = CliRunner().invoke(app, ["fit", "--config", "tiny", "--data", str(mini), "--out", str(tmp_path / "r"),
                                 "--device", "cpu", "--no-progress", "--init", str(tmp_path / "a" / "last.pt"),
                                 "--init-nets", "depth,posenet"])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1] == (
        "error: --init-nets depth,posenet: choose depth, pose or depth,pose"), r.output
    assert not (tmp_path / "r").exists()
    r = CliRunner().invoke(app, ["fit", "--config", "tiny", "--data", str(mini), "--out", str(tmp_path / "r"),
                                 "--device", "cpu", "--init-nets", "depth"])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1] == "error: --init-nets depth: needs --init CKPT"
