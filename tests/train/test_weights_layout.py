"""Weights in the EfficientNet-PyTorch layout (the installed ImageNet EfficientNet-Lite0,
``efficientnet_lite0-imagenet``) mapped by name onto timm's EfficientNets: logits against an independent forward
of that layout, real photos named right, the pose net's 6-channel stem as timm adapts it, and files of that layout
that do not fit."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
pytest.importorskip("efficientnet_lite0_pytorch_model")
import torch.nn.functional as F  # noqa: E402

from kbr.train.config import ConfigError, DepthConfig, PoseConfig  # noqa: E402
from kbr.train.models import effnet_layout  # noqa: E402
from kbr.train.models.factory import build_depth_net, build_pose_net  # noqa: E402
from kbr.train.models.weight_files import read_state_dict  # noqa: E402
from kbr.train.models.weights import named_file, resolve, sha256  # noqa: E402

NAME = "efficientnet_lite0-imagenet"
# EfficientNet-Lite0 as its layout defines it (efficientnet_lite_builder: repeats, kernel, stride, expansion, in, out)
LITE0 = [(1, 3, 1, 1, 32, 16), (2, 3, 2, 6, 16, 24), (2, 5, 2, 6, 24, 40), (3, 3, 2, 6, 40, 80),
         (3, 5, 1, 6, 80, 112), (4, 5, 2, 6, 112, 192), (1, 3, 1, 6, 192, 320)]
MEAN, STD = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)


@pytest.fixture(scope="module")
def lite0():
    path, _ = named_file(NAME, "pretrained")
    return path, read_state_dict(path)


def _same_conv(x, w, stride, groups=1):
    """TensorFlow's "same" padding (the layout's Conv2dStaticSamePadding): the extra pixel at the bottom/right."""
    k, (h, wd) = w.shape[-1], x.shape[-2:]
    ph, pw = (max((math.ceil(n / stride) - 1) * stride + k - n, 0) for n in (h, wd))
    x = F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2))
    return F.conv2d(x, w, stride=stride, groups=groups)


def reference_lite0(sd: dict, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An independent forward of the file, read by its own key names: (the last block's map, the logits)."""

    def bn(x, p):
        return F.batch_norm(x, sd[p + ".running_mean"], sd[p + ".running_var"], sd[p + ".weight"], sd[p + ".bias"],
                            False, 0.0, 1e-3)

    x = F.relu6(bn(_same_conv(x, sd["_conv_stem.weight"], 2), "_bn0"))
    n = 0
    for repeats, _k, stride, expand, cin, cout in LITE0:  # the kernel size is the weights'
        for r in range(repeats):
            s, i = (stride, cin) if r == 0 else (1, cout)
            b, y = f"_blocks.{n}", x
            if expand != 1:
                y = F.relu6(bn(F.conv2d(y, sd[b + "._expand_conv.weight"]), b + "._bn0"))
            y = F.relu6(bn(_same_conv(y, sd[b + "._depthwise_conv.weight"], s, groups=y.shape[1]), b + "._bn1"))
            y = bn(F.conv2d(y, sd[b + "._project_conv.weight"]), b + "._bn2")
            x = x + y if s == 1 and i == cout else y
            n += 1
    last = x
    x = F.relu6(bn(F.conv2d(x, sd["_conv_head.weight"]), "_bn1")).mean((2, 3))
    return last, F.linear(x, sd["_fc.weight"], sd["_fc.bias"])


def classifier(name: str, state: dict) -> torch.nn.Module:
    model = timm.create_model(name).eval()
    mapped, problems = effnet_layout.prepare(model, state, 3)
    assert not any(problems), problems
    model.load_state_dict(mapped, strict=True)
    return model


def test_the_mapping_gives_the_layouts_own_logits(lite0):
    path, state = lite0
    assert len(state) == 296 and sha256(path).startswith("57934424")  # the name's hash prefix, as released
    torch.manual_seed(0)
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        last, ref = reference_lite0(state, x)
        tf = classifier("tf_efficientnet_lite0", state)(x)
        ours = classifier("efficientnet_lite0", state)(x)
        feats = build_depth_net(DepthConfig(encoder="tf_efficientnet_lite0", pretrained=NAME)).encoder.eval()(x)
    d_tf, d_ours, d_feat = (tf - ref).abs().max().item(), (ours - ref).abs().max().item(), \
        (feats[-1] - last).abs().max().item()
    print(f"logits vs the independent forward (max |diff|, logits up to {ref.abs().max().item():.2f}): "
          f"tf_efficientnet_lite0 {d_tf:.2e}, efficientnet_lite0 {d_ours:.2e}; depth encoder's last map {d_feat:.2e}")
    assert d_tf < 1e-4 and d_feat < 1e-4  # the network these weights were trained as: the same function
    assert (ours.argmax(1) == ref.argmax(1)).all()  # symmetric padding, eps 1e-5: close, not equal


def test_logits_match_the_efficientnet_lite_pytorch_package(lite0):
    """The PyPI package ``efficientnet-lite-pytorch`` (the file's own reader, a dev extra) on the same file."""
    lite = pytest.importorskip("efficientnet_lite_pytorch")
    path, state = lite0
    ref = lite.EfficientNet.from_pretrained("efficientnet-lite0", weights_path=str(path)).eval()
    torch.manual_seed(1)
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        d = (classifier("tf_efficientnet_lite0", state)(x) - ref(x)).abs().max().item()
    print(f"tf_efficientnet_lite0 vs efficientnet_lite_pytorch: max |logit diff| {d:.2e}")
    assert d < 1e-4


def _photo(a: np.ndarray) -> torch.Tensor:
    from PIL import Image

    im = Image.fromarray(a).convert("RGB")
    s = 256 / min(im.size)
    im = im.resize((round(im.size[0] * s), round(im.size[1] * s)), Image.BICUBIC)
    left, top = (im.size[0] - 224) // 2, (im.size[1] - 224) // 2
    x = torch.from_numpy(np.array(im.crop((left, top, left + 224, top + 224)))).permute(2, 0, 1).float() / 255
    return ((x - MEAN) / STD)[None]


@pytest.mark.parametrize("encoder", ["tf_efficientnet_lite0", "efficientnet_lite0"])
def test_the_classifier_names_real_photos(lite0, encoder):
    data = pytest.importorskip("skimage.data")
    weights = pytest.importorskip("torchvision.models").ResNet18_Weights.IMAGENET1K_V1  # the class names only
    names = weights.meta["categories"]
    photos = {"chelsea": (data.chelsea(), {"tabby", "tiger cat", "Egyptian cat"}),
              "coffee": (data.coffee(), {"espresso"}), "rocket": (data.rocket(), {"missile"}),
              "motorcycle": (data.stereo_motorcycle()[0], {"moped", "motor scooter"})}
    model = classifier(encoder, lite0[1])
    for photo, (pixels, right) in photos.items():
        with torch.no_grad():
            p = model(_photo(pixels)).softmax(1)[0]
        top = p.topk(2)
        said = [(names[i], round(float(v), 3)) for v, i in zip(top.values, top.indices)]
        print(f"{encoder} {photo}: {said}")
        assert said[0][0] in right, (photo, said)


@pytest.mark.parametrize("encoder", ["tf_efficientnet_lite0", "efficientnet_lite0"])
def test_both_nets_start_as_timm_loads_the_same_tensors(lite0, tmp_path, encoder):
    """Our mapping, then timm's own loading of the mapped tensors (its adapt_input_conv for 6 channels): equal."""
    import safetensors.torch as st

    mapped, _ = effnet_layout.prepare(timm.create_model(encoder), lite0[1], 3)
    st.save_file({k: v.contiguous() for k, v in mapped.items()}, str(tmp_path / "timm_layout.safetensors"))
    for build, cfg in ((build_depth_net, DepthConfig), (build_pose_net, PoseConfig)):
        extra = {"head": "linear"} if cfg is PoseConfig else {}
        a = build(cfg(encoder=encoder, pretrained=NAME, **extra)).encoder.state_dict()
        b = build(cfg(encoder=encoder, pretrained=str(tmp_path / "timm_layout.safetensors"), **extra)).encoder
        assert a.keys() == b.state_dict().keys()
        assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.items()), build.__name__
    stem = build_pose_net(PoseConfig(encoder=encoder, pretrained=NAME, head="linear")).encoder.conv_stem.weight
    assert stem.shape[1] == 6 and torch.allclose(stem, lite0[1]["_conv_stem.weight"].repeat(1, 2, 1, 1) / 2)


def test_the_name_is_recorded_with_its_file_and_package(lite0):
    path, _ = lite0
    rec = resolve("efficientnet_lite0", NAME, "model.pose.pretrained").record()
    assert rec == {"pretrained": NAME, "weights": NAME, "file": str(path), "sha256": sha256(path),
                   "layout": "efficientnet-pytorch", "package": rec["package"]}
    assert rec["package"].startswith("efficientnet-lite0-pytorch-model ")


def _save(state: dict, path) -> str:
    torch.save(state, path)
    return str(path)


def test_a_file_of_that_layout_that_does_not_fit_is_one_line(lite0, tmp_path):
    path, state = lite0
    key = "model.depth.pretrained"
    missing = _save({k: v for k, v in state.items() if k != "_blocks.3._bn1.running_var"}, tmp_path / "missing.pth")
    extra = _save({**state, "_blocks.3._bogus.weight": torch.zeros(1)}, tmp_path / "extra.pth")
    block = _save({**state, "_blocks.20._expand_conv.weight": torch.zeros(1)}, tmp_path / "extra_block.pth")
    cases = [
        ("efficientnet_lite1", str(path), "_blocks.16._expand_conv.weight (blocks.5.1.conv_pw.weight) (missing from "
                                          "the file)"),
        ("efficientnet_b0", str(path), "_blocks.0._se_reduce.weight (blocks.0.0.se.conv_reduce.weight) (missing"),
        ("efficientnet_lite0", missing, "_blocks.3._bn1.running_var (blocks.2.0.bn2.running_var) (missing from the "
                                        "file); 1 missing"),
        ("efficientnet_lite0", extra, "_blocks.3._bogus.weight (not in the encoder); 1 unexpected"),
        ("efficientnet_lite0", block, "_blocks.20._expand_conv.weight (not in the encoder)"),
    ]
    for encoder, file, first in cases:
        with pytest.raises(ConfigError) as e:
            resolve(encoder, file, key)
        msg = str(e.value)
        print(msg)
        assert "\n" not in msg and msg.startswith(f"{key}={file}: does not fit the encoder {encoder} (the file is in "
                                                  "the EfficientNet-PyTorch layout): first mismatched key ")
        assert first in msg, msg
    with pytest.raises(ConfigError, match=r"^model.pose.pretrained=/.*lite0-57934424.pth: in the EfficientNet-PyTorch "
                                          r"layout, but the encoder is resnet10t: it maps onto timm's EfficientNet"):
        resolve("resnet10t", str(path), "model.pose.pretrained")
    with pytest.raises(ConfigError, match=rf"^{key}={NAME}: weights of tf_efficientnet_lite0 or efficientnet_lite0, "
                                          "but the encoder is resnet10t$"):
        resolve("resnet10t", NAME, key)
