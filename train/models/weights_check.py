"""Whether a weights file fits its encoder, checked before a run reads any data.

:func:`check_file` reads the file as the build will (``train.models.weight_files``: a damaged, truncated or
unsafe file is one line), then fits it to the encoder on the ``meta`` device (no memory, no initialisation): a file
in timm's layout through timm's own loading (its checkpoint filter, a strict load), a file in the EfficientNet-PyTorch
layout through ``train.models.effnet_layout``. A file of another architecture or variant, or with keys missing or
extra, is one line naming the key, the file and the first mismatched key. timm's classifier (``fc``, ``head.fc``,
``classifier``) may be missing or of another size: an encoder drops it.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

from kbr.train.config import ConfigError

_SIZE = re.compile(r"size mismatch for ([^:]+): copying a param with shape torch\.Size\(\[([^\]]*)\]\) from "
                   r"checkpoint, the shape in current model is torch\.Size\(\[([^\]]*)\]\)")


def _say(value: bool | str) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def _where(key: str, value: bool | str, file: Path, message: str) -> str:
    """``key=value: reason``, with the file named once (a ``weight_files`` message starts with the path)."""
    reason = message.removeprefix(f"{file}: ")
    named = Path(str(value)).expanduser().resolve() == file if isinstance(value, str) else False
    return f"{key}={_say(value)}: {reason}" if named else f"{key}={_say(value)}: {file}: {reason}"


def describe(missing: list[str], unexpected: list[str], shapes: list[str]) -> str:
    """The first mismatched key and the counts: ``first mismatched key X (missing from the file); 3 missing, ...``."""
    if missing:
        first = f"{missing[0]} (missing from the file)"
    elif unexpected:
        first = f"{unexpected[0]} (not in the encoder)"
    else:
        name, _, rest = shapes[0].partition(" ")
        first = f"{name} (shape {rest.replace(' vs ', ' in the file, ')} in the encoder)"
    counts = ", ".join(f"{len(v)} {what}" for v, what in ((missing, "missing"), (unexpected, "unexpected"),
                                                          (shapes, "of another shape")) if v)
    return f"first mismatched key {first}; {counts}"


def _timm_fit(model_name: str, file: Path) -> tuple[list[str], list[str], list[str]] | str | None:
    """Load ``file`` into ``model_name`` on the meta device as timm loads weights.

    Returns the mismatches (empty lists: it fits), an error in words, or None where the check cannot run (the
    build then decides).
    """
    import timm
    import torch

    pcfg = timm.models.get_pretrained_cfg(model_name)
    heads = (pcfg.classifier if isinstance(pcfg.classifier, (list, tuple)) else (pcfg.classifier,)) if (
        pcfg and pcfg.classifier) else ()
    head = tuple(f"{c}." for c in heads)
    try:
        with warnings.catch_warnings(), torch.device("meta"):
            warnings.simplefilter("ignore")
            timm.create_model(model_name, pretrained=True, pretrained_cfg_overlay={"file": str(file)})
        return [], [], []
    except RuntimeError as e:
        text = str(e)
        if "Error(s) in loading state_dict" not in text:
            return " ".join(text.split())[:300]
        missing, unexpected = [], []
        for line in text.splitlines():
            if "Missing key(s) in state_dict:" in line:
                missing = [k for k in re.findall(r'"([^"]+)"', line) if not k.startswith(head)]
            elif "Unexpected key(s) in state_dict:" in line:
                unexpected = [k for k in re.findall(r'"([^"]+)"', line) if not k.startswith(head)]
        shapes = [f"{m[1]} ({m[2]}) vs ({m[3]})" for m in _SIZE.finditer(text) if not m[1].startswith(head)]
        return missing, unexpected, shapes
    except Exception:  # a model whose loading does not run on the meta device: the build decides
        return None


def check_file(file: Path, encoder: str, model_name: str, key: str, value: bool | str) -> str | None:
    """Read a weights file and fit it to its encoder.

    Args:
        file: the local weights file.
        encoder: the encoder (``model.*.encoder``), for messages.
        model_name: the timm name the encoder is built as (the tag, where ``pretrained`` names one).
        key: the config key (``model.depth.pretrained``).
        value: its value.

    Returns:
        The file's layout: None for timm's, ``effnet_layout.LAYOUT`` for EfficientNet-PyTorch's.

    Raises:
        ConfigError: one line: the key, the file, and what is wrong with it (unreadable, unsafe, not a state dict,
            of another architecture or variant: the first mismatched key).
    """
    import timm
    import torch

    from kbr.train.models import effnet_layout
    from kbr.train.models.weight_files import read_state_dict

    try:
        state = read_state_dict(file)
    except ValueError as e:
        raise ConfigError(_where(key, value, file, str(e))) from None
    if effnet_layout.is_layout(state):
        with warnings.catch_warnings(), torch.device("meta"):
            warnings.simplefilter("ignore")
            model = timm.create_model(model_name)
        try:
            _, problems = effnet_layout.prepare(model, state, 3)
        except ValueError as e:
            raise ConfigError(_where(key, value, file, f"in the EfficientNet-PyTorch layout, but the encoder is "
                                                       f"{encoder}: {e}")) from None
        layout = effnet_layout.LAYOUT
        what = f"does not fit the encoder {encoder} (the file is in the EfficientNet-PyTorch layout)"
    else:
        problems, layout, what = _timm_fit(model_name, file), None, f"does not fit the encoder {encoder}"
    if isinstance(problems, str):
        raise ConfigError(_where(key, value, file, f"{what}: {problems}"))
    if problems and any(problems):
        raise ConfigError(_where(key, value, file, f"{what}: {describe(*problems)}"))
    return layout
