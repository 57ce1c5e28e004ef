"""Where an encoder's starting weights come from: ``model.depth.pretrained`` and ``model.pose.pretrained``.

A value is one of:

- ``false``: random weights; ``true``: timm's default weights for the encoder, from the Hugging Face hub or its
  local cache;
- a timm tag of the encoder (``convnext_base.fb_in1k``): those weights, from the hub or its cache;
- a path: a state-dict file (``.safetensors``, ``.pth``, ``.bin``) or a timm / Hugging Face model folder
  (``config.json`` beside ``model.safetensors`` or ``pytorch_model.bin``).

Every source ends as one local file that timm loads itself (``pretrained_cfg_overlay=dict(file=...)``): its
checkpoint filter (an original release's key layout), the classifier dropped, and the first convolution adapted
to the pose net's 6 input channels by ``timm.models.adapt_input_conv``, exactly as for timm's own weights.
:func:`check_pretrained` checks a value (a missing path, a tag timm does not know), :func:`resolve` finds or
fetches the file before a run loads any data, and stops at once, in one line, when the hub is offline and the
cache is empty; :func:`timm_args` is what the encoder builders pass to ``timm.create_model``.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

from kbr.train.config import ConfigError

SUFFIXES = (".safetensors", ".pth", ".bin")
FOLDER_FILES = ("model.safetensors", "pytorch_model.bin", "pytorch_model.pth", "model.pth")  # timm's order
HUB_FILES = ("model.safetensors", "pytorch_model.bin")  # timm: the safetensors file first, then the pickle
NOT_TIMM = ("hf-hub:", "hf_hub:", "local-dir:")  # encoder names that carry their own source
PROBE_S = 5.0  # how long the hub may take to answer a connection before it counts as unreachable


@dataclass(frozen=True)
class Source:
    """One encoder's weights, resolved.

    Attributes:
        key: the config key that named them (``model.depth.pretrained``).
        value: the key's value (``True``, a tag, a path).
        name: what the weights are: a timm tag (``convnext_base.fb_in1k``) or the file's path.
        file: the local file timm loads (None: not in the cache, and not fetched).
        hub: where a tag's weights come from (``timm/convnext_base.fb_in1k`` on the hub, or a URL), or None.
    """

    key: str
    value: bool | str
    name: str
    file: Path | None
    hub: str | None = None

    def record(self) -> dict:
        """What ``RUN/config.yaml`` keeps under ``resolved.weights``: the value, the weights, the file, its sha256."""
        return {"pretrained": self.value, "weights": self.name, "file": str(self.file) if self.file else None,
                "sha256": sha256(self.file) if self.file else None}


def sha256(path: Path) -> str:
    """The file's sha256 (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def is_path(value: str) -> bool:
    """Whether a ``pretrained`` string names a path (a separator, ``.``/``~`` first, a weights suffix) not a tag."""
    return (os.sep in value or "/" in value or value.startswith((".", "~")) or value.lower().endswith(SUFFIXES)
            or Path(value).exists())


def arch(encoder: str) -> str:
    """The timm architecture of an encoder name (``convnext_base.fb_in1k`` -> ``convnext_base``)."""
    return encoder.split(".", 1)[0]


def folder_file(folder: Path, key: str) -> Path:
    """The weights file of a model folder: timm's preferred names first, else its one weights file.

    Raises:
        ConfigError: none, or several with none of the preferred names.
    """
    for name in FOLDER_FILES:
        if (folder / name).is_file():
            return folder / name
    found = sorted(p for p in folder.iterdir() if p.is_file() and p.name.lower().endswith(SUFFIXES))
    if len(found) != 1:
        what = "no weights file" if not found else f"{len(found)} weights files ({', '.join(p.name for p in found)})"
        raise ConfigError(f"{key}={folder}: {what} in the folder (expected {' or '.join(FOLDER_FILES[:2])})")
    return found[0]


def _check_folder(folder: Path, encoder: str, key: str) -> None:
    """A model folder's ``config.json``, where it has one, must be for the encoder's architecture."""
    path = folder / "config.json"
    if not path.is_file():
        return
    try:
        cfg = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{key}={folder}: config.json is not JSON ({e})") from None
    name = cfg.get("architecture")
    if name and not encoder.startswith(NOT_TIMM) and arch(str(name)) != arch(encoder):
        raise ConfigError(f"{key}={folder}: its config.json is for {name}, the encoder is {encoder}")


def _pretrained_cfg(name: str, key: str) -> dict:
    import timm.models

    try:
        cfg = timm.models.get_pretrained_cfg(name, allow_unregistered=False)
    except RuntimeError:
        cfg = None
    if cfg is None:
        tags = [t.split(".", 1)[1] for t in timm.list_pretrained(f"{arch(name)}.*")]
        raise ConfigError(f"{key}={name}: timm has no such weights" + (
            f" ({arch(name)} has: {', '.join(tags)})" if tags else f" ({arch(name)} has no pretrained weights)"))
    return cfg.to_dict()


def check_pretrained(encoder: str, value: bool | str, key: str) -> None:
    """Check one ``pretrained`` value against its encoder, without reading weights or the network.

    Raises:
        ConfigError: a path that does not exist (or a file of another kind, a folder without weights), a tag
            timm does not know or of another architecture than the encoder, a tag for an ``hf-hub:`` or
            ``local-dir:`` encoder.
    """
    if isinstance(value, bool):
        return
    if is_path(value):
        p = Path(value).expanduser()
        if not p.exists():
            raise ConfigError(f"{key}={value}: no such file or folder")
        if p.is_file() and not p.name.lower().endswith(SUFFIXES):
            raise ConfigError(f"{key}={value}: a weights file is .safetensors, .pth or .bin")
        if p.is_dir():
            folder_file(p, key)
            _check_folder(p, encoder, key)
        return
    if encoder.startswith(NOT_TIMM):
        raise ConfigError(f"{key}={value}: the encoder {encoder} names its own weights; use {key}=true")
    if arch(value) != arch(encoder):
        raise ConfigError(f"{key}={value}: weights of {arch(value)}, but the encoder is {encoder} (name a tag of "
                          f"{arch(encoder)}, or {key}=true for timm's default)")
    _pretrained_cfg(value, key)


def _hub_names(pcfg: dict) -> tuple[str, ...]:
    return (pcfg["hf_hub_filename"],) if pcfg.get("hf_hub_filename") else HUB_FILES


def _url_cache(url: str) -> Path:
    import torch.hub

    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(urlparse(url).path)


def cached(pcfg: dict) -> Path | None:
    """The local copy of a timm tag's weights: the Hugging Face cache (``HF_HOME``), else torch's hub cache."""
    hub_id = pcfg.get("hf_hub_id")
    if hub_id:
        from huggingface_hub import try_to_load_from_cache

        repo, _, rev = hub_id.partition("@")
        for name in _hub_names(pcfg):
            found = try_to_load_from_cache(repo, name, revision=rev or None)
            if isinstance(found, str):
                return Path(found)
    if pcfg.get("url") and _url_cache(pcfg["url"]).is_file():
        return _url_cache(pcfg["url"])
    return None


def hub_offline() -> str | None:
    """Why the hub cannot be used now (``HF_HUB_OFFLINE`` set, or no answer in ``PROBE_S`` seconds), or None.

    The probe is one TCP connection to the hub's host, in a thread given ``PROBE_S`` seconds, so a node without
    a network (or without DNS) is known in seconds instead of after the hub client's retries.
    """
    import socket

    from huggingface_hub import constants

    if constants.HF_HUB_OFFLINE or os.environ.get("HF_HUB_OFFLINE", "").upper() in ("1", "ON", "YES", "TRUE"):
        return "HF_HUB_OFFLINE is set"
    url = urlparse(constants.ENDPOINT)
    host, port = url.hostname or "huggingface.co", url.port or (80 if url.scheme == "http" else 443)
    ok: list[bool] = []

    def probe() -> None:
        try:
            socket.create_connection((host, port), timeout=PROBE_S).close()
            ok.append(True)
        except OSError:
            pass

    t = threading.Thread(target=probe, daemon=True)
    t.start()
    t.join(PROBE_S)
    return None if ok else f"{host} cannot be reached"


def _fetch(pcfg: dict) -> Path:
    if pcfg.get("hf_hub_id"):
        from huggingface_hub import hf_hub_download
        from huggingface_hub.errors import EntryNotFoundError

        repo, _, rev = pcfg["hf_hub_id"].partition("@")
        names = _hub_names(pcfg)
        for i, name in enumerate(names):
            try:
                return Path(hf_hub_download(repo, name, revision=rev or None))
            except EntryNotFoundError:
                if i == len(names) - 1:
                    raise
    import torch.hub

    dest = _url_cache(pcfg["url"])
    dest.parent.mkdir(parents=True, exist_ok=True)
    torch.hub.download_url_to_file(pcfg["url"], str(dest), progress=False)
    return dest


def _offline_message(key: str, value: bool | str, name: str, hub: str, reason: str) -> str:
    from huggingface_hub import constants

    return (f"{key}={str(value).lower() if isinstance(value, bool) else value}: the {name} weights ({hub}) are not "
            f"in the cache ({constants.HF_HUB_CACHE}) and {reason}. Three ways out: fill the cache where there is "
            f"internet (python -c \"import timm; timm.create_model('{name}', pretrained=True)\" with the same "
            f"HF_HOME, then copy it here), name a weights file or model folder ({key}=/path/to/model.safetensors), "
            f"or start from random weights ({key}=false)")


def resolve(encoder: str, value: bool | str, key: str, fetch: bool = True) -> Source | None:
    """The weights a ``pretrained`` value names, as a local file (None for ``false``).

    Args:
        encoder: the timm encoder name.
        value: the ``pretrained`` value.
        key: its config key (for messages).
        fetch: download a tag's weights that are not in the cache (when False, ``Source.file`` is then None).

    Raises:
        ConfigError: what :func:`check_pretrained` refuses; weights not in the cache while the hub is offline
            (one line: the model, the cache, and the three ways out: a cache, a file, ``pretrained=false``); a
            download that fails.
    """
    if value is False:
        return None
    check_pretrained(encoder, value, key)
    if isinstance(value, str) and is_path(value):
        p = Path(value).expanduser().resolve()
        if p.is_dir():
            return Source(key, value, str(p), folder_file(p, key))
        return Source(key, value, str(p), p)
    if encoder.startswith(NOT_TIMM):  # timm reads the hub id or folder from the name itself
        return Source(key, value, encoder, None, hub=encoder)
    pcfg = _pretrained_cfg(value if isinstance(value, str) else encoder, key)
    name = f"{pcfg['architecture']}.{pcfg['tag']}" if pcfg.get("tag") else pcfg["architecture"]
    hub = f"{pcfg['hf_hub_id']} on the Hugging Face hub" if pcfg.get("hf_hub_id") else pcfg.get("url")
    file = cached(pcfg)
    if file is None and fetch:
        reason = hub_offline()
        if reason:
            raise ConfigError(_offline_message(key, value, name, hub, reason))
        try:
            file = _fetch(pcfg)
        except Exception as e:  # the hub client's errors are many; the message is what matters
            raise ConfigError(f"{key}: downloading the {name} weights ({hub}) failed: "
                              f"{' '.join(str(e).split())[:300]}") from None
    return Source(key, value, name, file, hub=hub)


def timm_args(encoder: str, pretrained: bool | str) -> tuple[str, dict]:
    """The model name and keyword arguments for ``timm.create_model`` that start ``encoder`` from ``pretrained``.

    A tag becomes the model name (timm then uses that tag's ``pretrained_cfg``: mean, std, first conv); a local
    file (a path, or a tag's weights found in the cache) goes in as ``pretrained_cfg_overlay=dict(file=...)``, so
    timm loads it without the network. A tag not in the cache is left to timm to download.
    """
    if pretrained is False:
        return encoder, {"pretrained": False}
    src = resolve(encoder, pretrained, "pretrained", fetch=False)
    name = pretrained if isinstance(pretrained, str) and not is_path(pretrained) else encoder
    if src.file is None:
        return name, {"pretrained": True}
    return name, {"pretrained": True, "pretrained_cfg_overlay": {"file": str(src.file)}}
