"""``kbr train export RUN/best.pt``: a depth model that runs without kbr (TorchScript; ONNX where its exporter is
installed), its input size, ImageNet standardisation and depth range recorded beside it and inside it; ``kbr eval
predict`` takes it, and its output is the checkpoint's within 1e-5. An existing file is never overwritten."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from kbr.train.export import load_depth_net
from kbr.train.trainer import fit
from tests.helpers import one_error_line, tiny_cfg

IMAGENET = {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}


def _kbr(*args) -> object:
    from kbr.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])



@pytest.fixture(scope="module")
def best(mini, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("export") / "run"
    fit(tiny_cfg(), [mini], run, device="cpu", max_steps=4, progress=False)  # step 4 ends epoch 1: best.pt
    return run / "best.pt"


def _without_kbr(model: Path, x: Path, y: Path) -> dict:
    """Run the exported model in a fresh interpreter where ``import kbr`` fails; returns its recorded info."""
    code = ("import json, sys\nsys.modules['kbr'] = None\nimport torch\nextra = {'kbr.json': ''}\n"
            f"m = torch.jit.load({str(model)!r}, _extra_files=extra)\n"
            f"with torch.no_grad():\n    torch.save(m(torch.load({str(x)!r})), {str(y)!r})\n"
            "rec = extra['kbr.json']\nprint(rec.decode() if isinstance(rec, bytes) else rec)\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=x.parent, capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def test_torchscript_runs_without_kbr_and_predicts_what_the_checkpoint_does(best, mini, tmp_path):
    out = tmp_path / "depth.pt"
    r = _kbr("train", "export", best, "--format", "torchscript", "--out", out)
    assert r.exit_code == 0, r.output
    assert f"{out}: TorchScript, input 1x3x48x64" in r.output and f"{out}.json" in r.output
    side = json.loads(Path(f"{out}.json").read_text())
    cfg = torch.load(best, map_location="cpu", weights_only=True)["config"]
    assert side["input_size"] == [48, 64] and {k: side[k] for k in IMAGENET} == IMAGENET
    assert (side["min_depth"], side["max_depth"]) == (cfg["model"]["depth"]["min_depth"],
                                                     cfg["model"]["depth"]["max_depth"])
    assert side["format"] == "torchscript" and side["source"]["step"] == 4 and side["output"].startswith("(B, 1, H, W)")
    assert side["provenance"]["data"][0]["name"] == "mini"
    x = torch.rand(2, 3, 48, 64, generator=torch.Generator().manual_seed(0))
    torch.save(x, tmp_path / "x.pt")
    assert _without_kbr(out, tmp_path / "x.pt", tmp_path / "y.pt") == side  # the archive holds the same record
    with torch.no_grad():
        want = load_depth_net(best)(x)
    got = torch.load(tmp_path / "y.pt")
    assert got.shape == want.shape == (2, 1, 48, 64)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)

    folder = mini / "frames" / "mini_v0" / "0000"
    r = _kbr("eval", "predict", out, folder, "--out", tmp_path / "a.npz", "--device", "cpu")  # its size: 48x64
    assert r.exit_code == 0, r.output
    r = _kbr("eval", "predict", best, folder, "--out", tmp_path / "b.npz", "--size", "48x64", "--device", "cpu")
    assert r.exit_code == 0, r.output
    with np.load(tmp_path / "a.npz") as a, np.load(tmp_path / "b.npz") as b:
        assert a["pred"].shape == (12, 48, 64) and a["size"].tolist() == [48, 64]
        np.testing.assert_allclose(a["pred"], b["pred"], rtol=0, atol=1e-5)


def test_export_never_overwrites_a_file_without_force(best, mini, tmp_path):
    out = tmp_path / "model.pt"
    out.write_bytes(b"mine")
    msg = one_error_line(_kbr("train", "export", best, "--out", out))
    assert msg == f"error: {out} exists: choose another --out, or --force to overwrite it"
    assert out.read_bytes() == b"mine" and not Path(f"{out}.json").exists()
    Path(f"{out}.json").write_text("{}")  # the record beside it counts too
    out.unlink()
    msg = one_error_line(_kbr("train", "export", best, "--out", out))
    assert msg == f"error: {out}.json exists: choose another --out, or --force to overwrite it"
    assert _kbr("train", "export", best, "--out", out, "--force").exit_code == 0
    assert json.loads(Path(f"{out}.json").read_text())["format"] == "torchscript"
    default = best.with_name("best.torchscript.pt")  # without --out: beside the checkpoint
    r = _kbr("train", "export", best, "--size", "64x96")  # another input size: traced and checked at it
    assert r.exit_code == 0 and default.is_file(), r.output
    assert json.loads(Path(f"{default}.json").read_text())["input_size"] == [64, 96]
    m = torch.jit.load(str(default))
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(m(x), load_depth_net(best)(x), rtol=0, atol=1e-5)
    folder = mini / "frames" / "mini_v0" / "0000"  # predict refuses another size than the one traced
    msg = one_error_line(_kbr("eval", "predict", default, folder, "--size", "48x64", "--out", tmp_path / "p.npz"))
    assert msg == (f"error: {default}: an exported model takes 64x96 (its record), not --size 48x64: drop --size, "
                   "or export again with --size 48x64"), msg


def test_export_of_something_else_is_one_line(best, tmp_path, monkeypatch):
    (tmp_path / "notes.pt").write_text("hello")
    msg = one_error_line(_kbr("train", "export", tmp_path / "notes.pt", "--out", tmp_path / "m.pt"))
    assert msg.startswith(f"error: {tmp_path / 'notes.pt'}: ") and "checkpoint" in msg
    msg = one_error_line(_kbr("train", "export", tmp_path / "none.pt"))
    assert msg == f"error: {tmp_path / 'none.pt'}: no such checkpoint"
    msg = one_error_line(_kbr("train", "export", best, "--size", "48", "--out", tmp_path / "m.pt"))
    assert msg == "error: --size '48': expected HxW, e.g. 384x640"
    msg = one_error_line(_kbr("train", "export", best, "--format", "tflite", "--out", tmp_path / "m.pt"))
    assert msg == "error: --format tflite: choose torchscript or onnx"
    from kbr.train import export_model

    def refuse(model, x):
        raise RuntimeError("Tracer cannot infer type of output\nmore lines")

    monkeypatch.setattr(export_model, "_trace", refuse)  # a net the tracer refuses: one line, nothing written
    msg = one_error_line(_kbr("train", "export", best, "--out", tmp_path / "m.pt"))
    assert msg == (f"error: {best}: the torchscript export failed at 48x64 (Tracer cannot infer type of output)")
    assert not (tmp_path / "m.pt").exists() and not (tmp_path / "m.pt.json").exists()


def test_onnx_equals_the_checkpoint(best, mini, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    out = tmp_path / "depth.onnx"
    r = _kbr("train", "export", best, "--format", "onnx", "--out", out)
    assert r.exit_code == 0, r.output
    side = json.loads(Path(f"{out}.json").read_text())
    assert side["format"] == "onnx" and side["input_size"] == [48, 64]
    x = torch.rand(3, 3, 48, 64, generator=torch.Generator().manual_seed(1))
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    meta = json.loads(session.get_modelmeta().custom_metadata_map["kbr.json"])
    assert meta == side
    (got,) = session.run(None, {session.get_inputs()[0].name: x.numpy()})
    with torch.no_grad():
        want = load_depth_net(best)(x).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    folder = mini / "frames" / "mini_v0" / "0000"
    r = _kbr("eval", "predict", out, folder, "--out", tmp_path / "a.npz", "--device", "cpu")
    assert r.exit_code == 0, r.output
    r = _kbr("eval", "predict", best, folder, "--out", tmp_path / "b.npz", "--size", "48x64", "--device", "cpu")
    with np.load(tmp_path / "a.npz") as a, np.load(tmp_path / "b.npz") as b:
        np.testing.assert_allclose(a["pred"], b["pred"], rtol=0, atol=1e-5)


def test_onnx_without_its_exporter_is_one_line(best, tmp_path):
    try:
        import onnxscript  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("the ONNX exporter is installed")
    msg = one_error_line(_kbr("train", "export", best, "--format", "onnx", "--out", tmp_path / "m.onnx"))
    assert msg.startswith("error: --format onnx needs the onnx and onnxscript packages (pip install"), msg
    assert not (tmp_path / "m.onnx").exists()
