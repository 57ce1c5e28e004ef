"""timm encoders: checking a name before anything is built, and building one with ``features_only=True``."""

from __future__ import annotations

import torch.nn as nn

from train.config import ConfigError, ModelConfig

N_SCALES = 4  # disparity outputs of every depth decoder: full, 1/2, 1/4, 1/8 resolution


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


def timm_encoder(name: str, pretrained: bool, in_chans: int = 3, **kwargs) -> nn.Module:
    """A timm model as a feature pyramid (``features_only=True``), its name checked first.

    Raises:
        ConfigError: an unknown name, or a model timm cannot build as a feature pyramid.
    """
    import timm

    check_encoder(name)
    try:
        return timm.create_model(name, pretrained=pretrained, features_only=True, in_chans=in_chans, **kwargs)
    except RuntimeError as e:  # timm: "features_only not implemented for ..."
        raise ConfigError(f"encoder {name!r} cannot be built with features_only=True: {e}") from None

