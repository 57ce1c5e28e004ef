"""Reading a weights file safely, and saying in words what is wrong with one that cannot be read.

A torch file is unpickled with ``torch.load(weights_only=True)``: tensors and plain types only. A file that needs
another global (it could run code when unpickled) is told apart from one that is no torch file at all (random
bytes, a YAML file, an empty file) or a damaged one (a truncated zip): the first is :class:`UnsafeFile`, the others
a ``ValueError`` saying what the file is. :func:`read_state_dict` reads a ``model.*.pretrained`` file
(``.safetensors``, ``.pth``, ``.bin``) as timm does (a ``state_dict``/``model`` entry unwrapped, DDP prefixes dropped).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch

PREFIXES = ("module.", "_orig_mod.")  # DDP and torch.compile wrappers (timm's clean_state_dict)
WRAPPERS = ("state_dict_ema", "model_ema", "state_dict", "model")  # timm's load_state_dict, in its order


class UnsafeFile(ValueError):
    """A torch file that needs globals beyond the allow-list (``names``): it could run code, so it is not loaded."""

    def __init__(self, path: Path, names: list[str]):
        self.names = names
        super().__init__(f"{path}: refused to unpickle {', '.join(names)}: a checkpoint may hold only tensors and "
                         "plain types (torch.load weights_only=True); this file needs more, so it could run code. "
                         "Re-save its state_dict in a trusted environment if you trust its source")


def looks_like(path: Path) -> str | None:
    """What a file that is no weights file looks like (empty, or text with its first line), else None."""
    size = path.stat().st_size
    if size == 0:
        return "the file is empty (0 bytes)"
    with open(path, "rb") as f:
        head = f.read(512)
    text = None
    for cut in range(4):  # the 512 bytes may end inside a character
        try:
            text = head[: len(head) - cut].decode("utf-8")
            break
        except UnicodeDecodeError:
            continue
    if text is None:
        return None
    if not text.strip() or any(not (c.isprintable() or c.isspace()) for c in text):
        return None
    first = text.strip().splitlines()[0][:60]
    return f"a text file ({size:,} bytes, starting {first!r})"


def not_a_torch_file(path: Path) -> str | None:
    """What a file is when it is no ``torch.save`` output at all, else None (it may still be a damaged one).

    ``torch.save`` writes a zip (``PK``; a truncated one still starts so), or in its legacy format a pickle of
    protocol 2 or later, whose first byte is the PROTO opcode ``0x80``. Random bytes that happen to unpickle a few
    opcodes before failing are still neither.
    """
    seen = looks_like(path)
    if seen:
        return seen
    with open(path, "rb") as f:
        head = f.read(2)
    return None if head == b"PK" or head[:1] == b"\x80" else "neither a torch.save zip nor a pickle"


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    line = lines[0] if lines else type(e).__name__
    return line.split(". ")[0] if len(line) > 120 else line  # torch's zip reader adds a paragraph of advice


def load_torch(path: str | Path, safe_globals: list | tuple = (), what: str = "torch checkpoint",
               map_location: str = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``, with ``safe_globals`` allowed besides.

    Raises:
        FileNotFoundError: no such file.
        UnsafeFile: the file needs other globals.
        ValueError: no torch file (empty, text, random bytes) or a damaged one (truncated), in words.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with torch.serialization.safe_globals(list(safe_globals)):
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        try:
            names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        except Exception:  # not a torch.save file at all
            names = None
        allowed = {n if isinstance(n, str) else f"{n.__module__}.{n.__qualname__}"
                   for g in safe_globals for n in ([g[1]] if isinstance(g, tuple) else [g])}
        names = [n for n in names if n not in allowed] if names is not None else None
        if names:
            raise UnsafeFile(path, names) from None
        if names is None:
            seen = not_a_torch_file(path) or "neither a torch.save zip nor a pickle"
            raise ValueError(f"{path}: not a {what}: {seen}") from None
        raise ValueError(f"{path}: not loadable as tensors and plain types ({_first_line(e)})") from None
    except (RuntimeError, EOFError, OSError, ValueError, IndexError, KeyError, AttributeError) as e:
        seen = not_a_torch_file(path)
        raise ValueError(f"{path}: not a {what}: {seen}" if seen else
                         f"{path}: a damaged or truncated {what} ({_first_line(e)})") from None


def _unwrap(obj: Any, path: Path) -> dict:
    if isinstance(obj, dict):
        for key in WRAPPERS:
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: holds a {type(obj).__name__}, not a state dict (names to tensors)")
    state = {}
    for k, v in obj.items():
        if not isinstance(v, torch.Tensor):
            raise ValueError(f"{path}: not a state dict: its entry {k!r} is a {type(v).__name__}, not a tensor")
        for p in PREFIXES:
            k = k.removeprefix(p)
        state[str(k)] = v
    if not state:
        raise ValueError(f"{path}: holds no tensors")
    return state


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A weights file's state dict: ``.safetensors`` by safetensors, anything else by :func:`load_torch`.

    Raises:
        UnsafeFile: a torch file that needs other globals.
        ValueError: a file that cannot be read (damaged, truncated, of another kind) or that is no state dict.
    """
    path = Path(path)
    if path.name.lower().endswith(".safetensors"):
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return _unwrap(load_file(str(path)), path)
        except SafetensorError as e:
            seen = looks_like(path)
            raise ValueError(f"{path}: not a safetensors file: {seen}" if seen else
                             f"{path}: a damaged or truncated safetensors file ({_first_line(e)})") from None
    return _unwrap(load_torch(path, what="torch weights file"), path)


def state_keys(path: str | Path) -> list[str]:
    """A weights file's keys, cheaply where the format allows (safetensors' header, a memory-mapped torch zip).

    Raises:
        UnsafeFile, ValueError: as :func:`read_state_dict`.
    """
    path = Path(path)
    if path.name.lower().endswith(".safetensors"):
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                keys = list(f.keys())
        except Exception:  # the full read says what is wrong
            return list(read_state_dict(path))
        return keys if keys and not all(k in WRAPPERS for k in keys) else list(read_state_dict(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # a legacy (non-zip) file cannot be memory-mapped; the full read says what is wrong
        return list(read_state_dict(path))
    return list(_unwrap(obj, path))
