"""The Hugging Face hub and torch's hub cache: where a timm tag's weights are found, fetched, or why they cannot be.

:func:`cached` finds a tag's file in the local caches, :func:`hub_offline` says in seconds why the hub cannot be
used, :func:`fetch` downloads (``train.models.weights.resolve`` calls them).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from urllib.parse import urlparse

HUB_FILES = ("model.safetensors", "pytorch_model.bin")  # timm: the safetensors file first, then the pickle
PROBE_S = 5.0  # how long the hub may take to answer a connection before it counts as unreachable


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


def fetch(pcfg: dict) -> Path:
    """Download a tag's weights (``pretrained_cfg``: the hub id, else its URL) into the cache; the file."""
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


def offline_message(key: str, value: bool | str, name: str, hub: str, reason: str) -> str:
    """The one line for weights that are not in the cache while the hub cannot be used, with the three ways out."""
    from huggingface_hub import constants

    return (f"{key}={str(value).lower() if isinstance(value, bool) else value}: the {name} weights ({hub}) are not "
            f"in the cache ({constants.HF_HUB_CACHE}) and {reason}. Three ways out: fill the cache where there is "
            f"internet (python -c \"import timm; timm.create_model('{name}', pretrained=True)\" with the same "
            f"HF_HOME, then copy it here), name a weights file or model folder ({key}=/path/to/model.safetensors), "
            f"or start from random weights ({key}=false)")
