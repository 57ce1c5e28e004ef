"""timm encoders: checking a name before anything is built, and building one with ``features_only=True``."""

from __future__ import annotations

import torch.nn as nn

from kbr.train.config import ConfigError, ModelConfig

N_SCALES = 4  # disparity outputs of every depth decoder: full, 1/2, 1/4, 1/8 resolution
# Every net's input standardisation, whatever its encoder's own pretrained_cfg says (BEiT's is 0.5 / 0.5): the
# authors standardise all nets with ImageNet's statistics (src/tools/ops.py, api/quickstart/run.py).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def check_encoder(name: str, key: str = "encoder") -> None:
    """Fail unless ``name`` is a timm model (a pretrained tag such as ``.a1_in1k`` or an ``hf-hub:`` name passes).

    Args:
        name: the timm model name.
        key: the config key that named it (for the message).

    Raises:
        ConfigError: an unknown name, with the closest timm model names.
    """
    import difflib

    import timm

    if not isinstance(name, str) or name.startswith(("hf-hub:", "hf_hub:", "local-dir:")) or timm.is_model(name):
        return
    near = difflib.get_close_matches(str(name).split(".")[0], timm.list_models(), n=5, cutoff=0.6)
    raise ConfigError(f"{key}={name}: unknown timm model" + (f" (closest: {', '.join(near)})" if near else
                                                            " (see timm.list_models())"))


def check_encoders(cfg: ModelConfig) -> None:
    """:func:`check_encoder` on the depth and pose encoders of a ``model`` section (before building anything).

    Raises:
        ConfigError: an encoder that is not a timm model.
    """
    check_encoder(cfg.depth.encoder, "model.depth.encoder")
    check_encoder(cfg.pose.encoder, "model.pose.encoder")


def timm_encoder(name: str, pretrained: bool | str, in_chans: int = 3, **kwargs) -> nn.Module:
    """A timm model as a feature pyramid (``features_only=True``), its name checked first.

    Args:
        name: the timm model name.
        pretrained: where its weights come from (``train.models.weights``: false, true, a timm tag, a path, a
            named weights file).
        in_chans: input channels (timm adapts the first convolution of 3-channel weights).
        **kwargs: more arguments of ``timm.create_model``.

    Raises:
        ConfigError: an unknown name or weights, weights that do not fit (the first mismatched key), or a model
            timm cannot build as a feature pyramid.
    """
    import timm

    from kbr.train.models.weights import load_layout, timm_args

    check_encoder(name)
    model_name, weights = timm_args(name, pretrained)
    try:
        model = timm.create_model(model_name, features_only=True, in_chans=in_chans, **weights, **kwargs)
    except RuntimeError as e:  # timm: "features_only not implemented for ...", or weights that do not load
        if "Error(s) in loading state_dict" in str(e):
            from kbr.train.models.weights import resolve

            resolve(name, pretrained, "pretrained", fetch=False, check=True)  # raises the one line
        raise ConfigError(f"encoder {name!r} cannot be built with features_only=True: {e}") from None
    load_layout(model, name, pretrained, in_chans)  # a file timm cannot read (EfficientNet-PyTorch layout)
    return model

