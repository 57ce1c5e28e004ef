"""The KBR authors' Lightning checkpoint (built here in their layout, random weights), safe loading, --init."""

import collections
import sys
import types

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

torch = pytest.importorskip("torch")
F = torch.nn.functional

from kbr.cli import app  # noqa: E402
from kbr.train.checkpoints import is_lightning_checkpoint, load_checkpoint, ours_to_lightning  # noqa: E402
from kbr.train.models.factory import create_depth_net  # noqa: E402

ENCODER = "resnet10t"
MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def kbr(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


class AttributeDict(dict):
    """Pickled under Lightning's name (pytorch_lightning.utilities.parsing.AttributeDict), as Lightning writes it."""


def lightning_ckpt(path, seed=0, out_scales=(0, 1, 2, 3)):
    """A checkpoint in the layout of the authors' kbr.ckpt, from our net with random weights."""
    torch.manual_seed(seed)
    net = create_depth_net(ENCODER, "dispnet", pretrained=False)
    with torch.no_grad():  # the heads' random init gives a near-constant output: widen it
        for head in net.decoder.heads.values():
            head.conv.weight.mul_(30)
    state = collections.OrderedDict(ours_to_lightning(net.state_dict(), list(out_scales)))
    state["nets.pose.encoder.conv1.weight"] = torch.zeros(4, 6, 3, 3)  # the other nets are ignored
    names = ("pytorch_lightning", "pytorch_lightning.utilities", "pytorch_lightning.utilities.parsing")
    fakes = {n: types.ModuleType(n) for n in names}
    fakes[names[-1]].AttributeDict = AttributeDict
    AttributeDict.__module__ = names[-1]
    sys.modules.update(fakes)  # stand-ins, only while saving: loading must work without Lightning
    try:
        hp = AttributeDict(cfg={"net": {"depth": {"enc_name": ENCODER, "pretrained": True, "dec_name": "monodepth",
                                                  "out_scales": list(out_scales)},
                                        "pose": {"enc_name": "convnext_tiny", "learn_K": True}},
                                "loader": {"batch_size": 4}})
        torch.save({"epoch": 59, "global_step": 450000, "pytorch-lightning_version": "1.8.6", "state_dict": state,
                    "hyper_parameters": hp, "hparams_name": "kwargs",
                    "optimizer_states": [{"state": {}, "param_groups": [{"lr": 1e-5, "params": [0]}]}],
                    "lr_schedulers": [{"_last_lr": [1e-5]}],
                    "callbacks": {"ModelCheckpoint{'monitor': 'loss'}": {"best_model_score": torch.tensor(0.1),
                                                                        "dirpath": "/models/kbr/base"}}}, path)
    finally:
        for n in names:
            del sys.modules[n]
    return net, state


def authors_prediction(state, image, out_scales=(0, 1, 2, 3)):
    """What the authors' api/quickstart/run.py predicts, written from their code: the sigmoid disparity at the
    image's size, with their resize rule, ImageNet standardisation and monodepth decoder (keys as in kbr.ckpt)."""
    import timm

    enc = timm.create_model(ENCODER, features_only=True, pretrained=False)
    enc.load_state_dict({k[len("nets.depth.encoder."):]: v for k, v in state.items()
                         if k.startswith("nets.depth.encoder.")})
    enc.eval()
    img = torch.as_tensor(np.asarray(image, np.float32) / 255.0).permute(2, 0, 1)[None]
    h, w = img.shape[-2:]
    new_h, new_w = (int(640 * h / w), 640) if w >= h else (384, int(384 * w / h))  # get_img_shape
    new_h, new_w = round(new_h / 32) * 32, round(new_w / 32) * 32
    x = F.interpolate(img, size=(new_h, new_w), mode="bilinear", align_corners=False)
    x = (x - torch.tensor(MEAN).view(1, 3, 1, 1)) / torch.tensor(STD).view(1, 3, 1, 1)

    def conv(z, k, act):
        z = F.conv2d(F.pad(z, (1, 1, 1, 1), mode="reflect"), state[f"{k}.weight"], state[f"{k}.bias"])
        return F.elu(z) if act else z

    with torch.no_grad():
        feat = enc(x)
        sc = enc.feature_info.reduction()
        z, d = feat[-1], "nets.depth.decoders.disp.decoder"
        for n, i in enumerate(range(4, -1, -1)):
            z = F.interpolate(conv(z, f"{d}.{2 * n}.conv", True), scale_factor=2, mode="nearest")
            if 2**i in sc:
                z = torch.cat([z, feat[sc.index(2**i)]], 1)
            z = conv(z, f"{d}.{2 * n + 1}.conv", True)
            if i == 0:
                disp = torch.sigmoid(conv(z, f"{d}.{10 + list(out_scales).index(0)}", False))
        return F.interpolate(disp, size=(h, w), mode="bilinear", align_corners=False)[0, 0].numpy(), (new_h, new_w)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("kbr") / "kbr.ckpt"
    net, state = lightning_ckpt(path)
    return path, net, state


def test_authors_checkpoint_predicts_what_their_quickstart_predicts(ckpt, tmp_path):
    path, _, state = ckpt
    assert is_lightning_checkpoint(path)
    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    images = {"a_landscape.png": rng.integers(0, 255, (50, 90, 3), dtype=np.uint8),
              "b_portrait.png": rng.integers(0, 255, (90, 50, 3), dtype=np.uint8)}
    for name, img in images.items():
        Image.fromarray(img).save(folder / name)
    for name, img in images.items():
        one = tmp_path / name.split(".")[0]
        one.mkdir()
        Image.fromarray(img).save(one / name)
        code, out = kbr("eval", "predict", path, one, "--out", tmp_path / f"{name}.npz", "--device", "cpu")
        assert code == 0, out
        with np.load(tmp_path / f"{name}.npz") as z:
            pred, size = z["pred"][0], tuple(z["size"])
        ref, ref_size = authors_prediction(state, img)
        assert size == ref_size  # 352x640 (landscape: 640 wide), 384x224 (portrait: 384 high)
        ours = F.interpolate(torch.from_numpy(pred)[None, None], size=img.shape[:2], mode="bilinear",
                             align_corners=False)[0, 0].numpy()
        # ours is the authors' scaled disparity (depth range 0.1-100): an affine map of the quickstart's sigmoid
        assert np.allclose(ours, 1 / 100 + (1 / 0.1 - 1 / 100) * ref, rtol=1e-4, atol=1e-5)
        assert ref.std() > 0.01  # a prediction with structure, not a constant


def test_missing_coarse_heads_and_foreign_nets(tmp_path):
    path = tmp_path / "fine_only.ckpt"
    _, state = lightning_ckpt(path, out_scales=(0,))
    from kbr.train.export import load_lightning_depth_net

    model = load_lightning_depth_net(path)  # a net trained with out_scales [0] still predicts
    assert model(torch.rand(1, 3, 64, 96)).shape == (1, 1, 64, 96)
    ck = load_checkpoint(path)
    ck["hyper_parameters"]["cfg"]["net"]["depth"]["dec_name"] = "ddvnet"
    torch.save(ck, tmp_path / "ddv.ckpt")
    Image.fromarray(np.zeros((32, 48, 3), np.uint8)).save(tmp_path / "x.png")
    code, out = kbr("eval", "predict", tmp_path / "ddv.ckpt", tmp_path, "--out", tmp_path / "p.npz")
    assert code == 2 and "only the authors' 'monodepth' decoder" in out


class Evil:
    """Pickles as a call to os.system: what weights_only=True exists to refuse."""

    def __reduce__(self):
        import os

        return os.system, ("echo pwned > /dev/null",)


def test_checkpoints_are_loaded_safely(tmp_path, ckpt):
    # our own checkpoints (NumPy RNG state included) and the authors' Lightning file load with weights_only=True
    import random

    torch.save({"kbr_format": 1, "rng": [{"numpy": np.random.get_state(), "python": random.getstate(),
                                          "torch": torch.get_rng_state()}]}, tmp_path / "ours.pt")
    assert load_checkpoint(tmp_path / "ours.pt")["rng"][0]["numpy"][0] == "MT19937"
    lightning = load_checkpoint(ckpt[0])
    assert lightning["hyper_parameters"]["cfg"]["net"]["depth"]["enc_name"] == ENCODER
    # a file that needs more than tensors and plain types is refused, naming what it wanted
    torch.save({"kbr_format": 1, "config": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match=r"refused to unpickle posix.system.*weights_only=True"):
        load_checkpoint(tmp_path / "evil.pt")
    Image.fromarray(np.zeros((32, 48, 3), np.uint8)).save(tmp_path / "x.png")
    code, out = kbr("eval", "predict", tmp_path / "evil.pt", tmp_path, "--out", tmp_path / "p.npz")
    assert code == 2 and out.startswith(f"error: {tmp_path / 'evil.pt'}: refused to unpickle posix.system")
    assert len(out.strip().splitlines()) == 1


def test_init_starts_the_depth_net_from_a_checkpoint(tmp_path, ckpt):
    from kbr.train.trainer import fit
    from tests.helpers import make_dataset, tiny_cfg

    data = make_dataset(tmp_path / "data", "mini")
    cfg = tiny_cfg(**{"optim.lr": 1e-12, "model.depth.encoder": ENCODER})  # the weights stay as loaded
    path, net, _ = ckpt
    fit(cfg, [data], tmp_path / "from_authors", device="cpu", max_steps=1, progress=False, init=path)
    after = load_checkpoint(tmp_path / "from_authors" / "last.pt")
    for k, v in net.named_parameters():  # (BatchNorm statistics move in a training step; weights barely)
        assert torch.allclose(after["model"]["depth"][k], v, atol=1e-8), k
    assert after["optimizer"]["state"] and after["step"] == 1  # a fresh optimizer: one step of its own
    # from our own checkpoint: its depth net, not its pose net, optimizer or step count
    fit(cfg, [data], tmp_path / "again", device="cpu", max_steps=1, progress=False,
        init=tmp_path / "from_authors" / "last.pt")
    again = load_checkpoint(tmp_path / "again" / "last.pt")
    assert all(torch.allclose(again["model"]["depth"][k], after["model"]["depth"][k], atol=1e-8)
               for k, _ in net.named_parameters())
    assert again["step"] == 1
    # another architecture is a one-line error (exit 2)
    code, out = kbr("train", "fit", "--config", "tiny", "--data", data, "--out", tmp_path / "bad", "--init", path,
                    "--device", "cpu", "--no-progress", "--max-steps", "1", "--set", "data.workers=0",
                    "--set", "model.depth.encoder=resnet14t")
    assert code == 2 and "its depth net is resnet10t + dispnet, the config's model.depth is resnet14t" in out
    code, out = kbr("train", "fit", "--config", "tiny", "--data", data, "--out", tmp_path / "bad",
                    "--init", tmp_path / "nope.ckpt")
    assert code == 2 and "--init" in out and "no such checkpoint" in out
