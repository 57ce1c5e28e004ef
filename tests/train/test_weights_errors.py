"""Bad weights files stop ``kbr train fit`` in one line, exit 2, before any data is read: ``model.*.pretrained``
(a truncated .safetensors, a truncated or random .pth, weights of another architecture) and ``--init`` (a YAML
file, an empty .pt, random bytes)."""

import os
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
st = pytest.importorskip("safetensors.torch")

from tests.helpers import REPO  # noqa: E402


@pytest.fixture
def data(tmp_path):
    """A dataset whose frames.parquet is garbage: a run that read its data would fail on it, not on the weights."""
    (tmp_path / "data" / "index").mkdir(parents=True)
    (tmp_path / "data" / "index" / "frames.parquet").write_bytes(b"not parquet")
    return tmp_path / "data"


def resnet(path, arch="resnet10t"):
    sd = timm.create_model(arch).state_dict()
    st.save_file(sd, str(path)) if path.suffix == ".safetensors" else torch.save(sd, path)
    return path


def truncated(path, src):
    b = src.read_bytes()
    path.write_bytes(b[: len(b) // 2])
    return path


def fit_cli(data, out, *args):
    from typer.testing import CliRunner

    from kbr.train.cli import app

    r = CliRunner().invoke(app, ["fit", "--config", "tiny", "--data", str(data), "--out", str(out), "--device", "cpu",
                                 "--no-progress", *map(str, args)])
    lines = r.output.strip().splitlines()
    return r.exit_code, lines


def one_line(code, lines, out, start):
    print(lines[-1] if lines else "(no output)")
    assert code == 2 and len(lines) == 1 and "Traceback" not in lines[0], (code, lines[-5:])
    assert lines[0].startswith(start), lines[0]
    assert not out.exists()  # stopped before the run began
    return lines[0]


def test_a_truncated_safetensors_is_one_line_from_the_real_command(tmp_path, data):
    """Was an uncaught SafetensorError traceback (exit 1)."""
    bad = truncated(tmp_path / "cut.safetensors", resnet(tmp_path / "w.safetensors"))
    proc = subprocess.run([sys.executable, "-m", "kbr", "train", "fit", "--config", "tiny", "--data", str(data),
                           "--out", str(tmp_path / "r"), "--set", f"model.depth.pretrained={bad}"],
                          cwd=REPO, capture_output=True, text=True, timeout=300, env={**os.environ})
    err = proc.stderr.strip()
    print(err)
    assert proc.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith(f"error: model.depth.pretrained={bad}: a damaged or truncated safetensors file ("), err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("case", ["truncated_pth", "random_pth", "other_arch", "pose_other_arch"])
def test_a_bad_pretrained_file_is_one_line(tmp_path, data, case):
    good = resnet(tmp_path / "w.pth")
    if case == "truncated_pth":
        bad, what = truncated(tmp_path / "cut.pth", good), "a damaged or truncated torch weights file ("
    elif case == "random_pth":
        (tmp_path / "random.pth").write_bytes(b"\x13" + os.urandom(4095))  # neither "PK" nor pickle's PROTO first
        bad, what = tmp_path / "random.pth", "not a torch weights file: neither a torch.save zip nor a pickle"
    else:  # resnet18's weights for tiny's resnet10t: the first key that differs, and the counts
        bad = resnet(tmp_path / "resnet18.safetensors", "resnet18")
        what = ("does not fit the encoder resnet10t: first mismatched key conv1.0.weight (missing from the file); "
                "23 missing, 64 unexpected, 3 of another shape")
    key = "model.pose.pretrained" if case.startswith("pose") else "model.depth.pretrained"
    code, lines = fit_cli(data, tmp_path / "r", "--set", f"{key}={bad}")
    msg = one_line(code, lines, tmp_path / "r", f"error: {key}={bad}: ")
    assert what in msg, msg


@pytest.mark.parametrize("case", ["yaml", "empty", "random"])
def test_a_bad_init_file_is_one_line(tmp_path, data, case):
    """Was about 100 lines ending in IndexError (an empty .pt), or said a YAML file or random bytes might run code."""
    path = tmp_path / {"yaml": "tiny.yaml", "empty": "empty.pt", "random": "random.pt"}[case]
    if case == "yaml":
        path.write_text((REPO / "train" / "configs" / "tiny.yaml").read_text())
        what = "not a torch checkpoint: a text file ("
    elif case == "empty":
        path.write_bytes(b"")
        what = "not a torch checkpoint: the file is empty (0 bytes)"
    else:
        path.write_bytes(b"\x13" + os.urandom(4095))  # anything but zip's "PK" or pickle's PROTO first
        what = "not a torch checkpoint: neither a torch.save zip nor a pickle"
    code, lines = fit_cli(data, tmp_path / "r", "--init", path)
    msg = one_line(code, lines, tmp_path / "r", f"error: --init {path}: ")
    assert msg == f"error: --init {path}: {what}" or msg.startswith(f"error: --init {path}: {what}"), msg
    assert "could run code" not in msg


def test_a_file_that_needs_code_is_still_refused_as_such(tmp_path, data):
    class Evil:
        def __reduce__(self):
            return (os.system, ("true",))

    torch.save({"state_dict": Evil()}, tmp_path / "evil.pt")
    code, lines = fit_cli(data, tmp_path / "r", "--init", tmp_path / "evil.pt")
    msg = one_line(code, lines, tmp_path / "r", f"error: --init {tmp_path / 'evil.pt'}: refused to unpickle ")
    assert "could run code" in msg


def test_random_bytes_are_never_called_a_damaged_checkpoint(tmp_path):
    """Was flaky: random bytes that happened to unpickle a few opcodes said "damaged or truncated" (1 run in ~20)."""
    import numpy as np

    from kbr.train.models.weight_files import load_torch

    rng = np.random.default_rng(0)
    path = tmp_path / "random.pt"
    for _ in range(300):
        blob = rng.bytes(4096)
        if blob[:1] == b"\x80" or blob[:2] == b"PK":
            continue
        path.write_bytes(blob)
        with pytest.raises(ValueError, match="neither a torch.save zip nor a pickle"):
            load_torch(path)
