"""What made a run: its data, its code, its command and its machine (``resolved`` in ``RUN/config.yaml``).

:func:`data_record` identifies a curated dataset by what training reads of it: the absolute path, the index build
id (``curate.index.GENERATION`` of ``frames.parquet``, the id ``curate.index.index_problem`` pairs), frame and video
counts, and a fingerprint (sha256) of the index rows training reads (every column of ``train.data.COLUMNS``, rows
sorted by video, segment and frame), so an index rebuilt with the same rows is the same data, and so is a moved
folder.
:func:`data_changes` says what differs between two records: a resume on other data is refused with it
(``train.state.resume_run``). :func:`session_record` is one ``kbr train fit`` call: the config name, the command
line and working folder, the kbr version and git commit (and whether the tree had uncommitted changes), Python,
torch, timm and CUDA versions, the device and the world size. A resumed run adds a session, so a run trained in
chunks says what trained each chunk. ``last.pt`` and ``best.pt`` hold the same record under ``provenance``.
"""

from __future__ import annotations

import hashlib
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from kbr.curate.index import GENERATION
from kbr.train.data import COLUMNS

ORDER = ("video_id", "segment", "frame")  # the fingerprint's row order: independent of how the index was written


def fingerprint(table: pa.Table) -> str:
    """sha256 (hex) of ``table``'s ``train.data.COLUMNS``, rows sorted by video, segment and frame."""
    t = table.select(list(COLUMNS)).sort_by([(c, "ascending") for c in ORDER])
    h = hashlib.sha256()
    for name in COLUMNS:
        col = t.column(name)
        h.update(name.encode() + b"\x1d")
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            values = col.to_numpy(zero_copy_only=False)
            h.update("\x1f".join("\x00" if v is None else v for v in values).encode())
        else:
            h.update(np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64).tobytes())
        h.update(b"\x1e")
    return h.hexdigest()


def data_record(path: str | Path) -> dict:
    """What identifies one ``--data`` folder ``DIR/<dataset>``.

    Returns:
        ``path`` (absolute), ``name``, ``index_build`` (None for an index written before build ids), ``frames``,
        ``videos`` (with frames), ``train_frames``, ``val_frames`` and ``fingerprint`` (:func:`fingerprint`).
    """
    path = Path(path).resolve()
    index = path / "index" / "frames.parquet"
    table = pq.read_table(index, columns=list(COLUMNS))
    build = (table.schema.metadata or {}).get(GENERATION)
    split = table.column("split").to_numpy(zero_copy_only=False).astype(str)
    return {"path": str(path), "name": path.name, "index_build": build.decode() if build else None,
            "frames": table.num_rows, "videos": len(set(table.column("video_id").to_pylist())),
            "train_frames": int((split == "train").sum()), "val_frames": int((split == "val").sum()),
            "fingerprint": fingerprint(table)}


def data_records(paths: Sequence[str | Path]) -> list[dict]:
    """:func:`data_record` of each ``--data`` folder, in order."""
    return [data_record(p) for p in paths]


def _rows(rec: dict) -> str:
    return f"{rec['frames']} frames of {rec['videos']} videos, rows {rec['fingerprint'][:12]}"


def data_changes(was: Sequence[dict], now: Sequence[dict]) -> list[str]:
    """What differs between a run's data records and this call's, in words (empty: the same data).

    A dataset is the same when its name and its rows are (:func:`fingerprint`); its path and index build may change
    (a moved folder, an index rebuilt from the same records).
    """
    out = []
    for i, (a, b) in enumerate(zip(was, now), 1):
        if a["name"] != b["name"]:
            out.append(f"--data {i}: {a['path']} -> {b['path']}")
        elif a["fingerprint"] != b["fingerprint"]:
            out.append(f"--data {i} ({b['path']}): its index changed ({_rows(a)} -> {_rows(b)})")
    if len(was) != len(now):
        out.append(f"{len(was)} datasets ({', '.join(r['path'] for r in was)}) -> {len(now)} "
                   f"({', '.join(r['path'] for r in now)})")
    return out


def git_state(folder: Path) -> dict:
    """``commit`` and ``dirty`` (tracked files changed) of the git tree ``folder`` is tracked in; None each otherwise.

    ``folder`` is the ``kbr`` package's; an installed copy (a wheel, even in a virtual environment inside a
    repository) is tracked in no tree.
    """
    def git(*args: str) -> str | None:
        try:
            p = subprocess.run(["git", *args], cwd=folder, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return p.stdout.strip() if p.returncode == 0 else None

    tracked = git("ls-files", "--error-unmatch", "__init__.py") is not None  # our source, not an install in a repo
    commit = git("rev-parse", "HEAD") if tracked else None
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def command_line() -> str:
    """This process's command as typed: ``kbr train fit ...``, or ``python -m kbr ...`` for a module run."""
    argv = list(sys.argv)
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if argv and argv[0].endswith("__main__.py") and spec is not None and spec.name:
        argv = [sys.executable, "-m", spec.name.removesuffix(".__main__"), *argv[1:]]
    return shlex.join(argv)


def session_record(config_name: str | None, device, world_size: int, from_step: int, stop_at: int) -> dict:
    """One ``fit`` call: what ran it, where, from which step to which.

    Args:
        config_name: the config as the user named it (``--config``), or None.
        device: the torch device the run trains on.
        world_size: processes.
        from_step: steps already done (a resume's).
        stop_at: the step this call stops at.

    Returns:
        ``started`` (UTC), ``from_step``, ``stop_at``, ``config``, ``command``, ``cwd``, ``kbr``, ``git``
        (:func:`git_state`), ``python``, ``torch``, ``timm``, ``cuda`` (torch's CUDA build, None on a CPU build),
        ``device`` (its name; a GPU's model too) and ``world_size``.
    """
    import timm
    import torch

    import kbr

    device = torch.device(device)
    name = str(device)
    if device.type == "cuda":
        name = f"{device} ({torch.cuda.get_device_name(device)})"
    return {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "from_step": int(from_step),
            "stop_at": int(stop_at), "config": config_name, "command": command_line(), "cwd": str(Path.cwd()),
            "kbr": kbr.__version__, "git": git_state(Path(kbr.__file__).resolve().parent),
            "python": sys.version.split()[0], "torch": str(torch.__version__), "timm": str(timm.__version__),
            "cuda": torch.version.cuda, "device": name, "world_size": int(world_size)}
