"""The options a dataset was curated with, read back from disk, so that a run that does not name them keeps them.

Every run ends by rebuilding the index, and the index depends on the frame options (which frames are kept, the
split, the shot filters). A run that does not take those options (``kbr curate download``) or is not given them
(``kbr curate index`` or ``shots`` typed without them) must not rebuild the index with the defaults: every video
would turn ``stale`` and ``frames.parquet`` would empty. So an option not given on the command line takes the
value the dataset was curated with:

1. what the committed frames were made with: the ``options`` of the per-video markers
   (``frames/<id>/_done.json``), the value most of them share (a row's own trims do not count);
2. else the resolved settings of the last index build (``index/config.json``), which also hold the options that
   only decide the index (``--val-frac``, ``--split-gap``, ``--shot-train-frac``);
3. else the built-in default.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path

from kbr.curate.frames import DONE, recover_swaps
from kbr.curate.index import read_config
from kbr.curate.util import TMP_MARK, LockError, read_json, run_lock


def _none_or_float(text) -> float | None:
    return None if text in (None, "None", "") else float(text)


# CLI option name -> (how to read the stored text, where index/config.json keeps it)
OPTIONS: dict[str, tuple] = {
    "kind": (str, ("kind",)),
    "fps": (float, ("fps",)),
    "keep": (int, ("keep",)),
    "every": (int, ("every",)),
    "trim_start_s": (float, ("trim_start_s",)),
    "trim_end_s": (float, ("trim_end_s",)),
    "image_format": (str, ("image_format",)),
    "jpeg_quality": (int, ("jpeg_quality",)),
    "val_frac": (float, ("val_frac",)),
    "split_gap": (int, ("split_gap",)),
    "shot_train_frac": (float, ("shot_train_frac",)),
    "detector": (str, ("detect", "detector")),
    "threshold": (_none_or_float, ("detect", "threshold")),
    "detect_width": (int, ("detect", "detect_width")),
    "shot_margin_s": (float, ("detect", "margin_s")),
    "min_shot_s": (float, ("thresholds", "min_shot_s")),
    "static_px": (float, ("thresholds", "static_px")),
    "zoom_ratio": (float, ("thresholds", "zoom_ratio")),
    "blur_var": (float, ("thresholds", "blur_var")),
}


def _from_config(data_dir: Path) -> dict:
    cfg = read_config(data_dir.parent, data_dir.name)  # the build's own, from its tables (config.json may lag)
    out: dict = {}
    if not isinstance(cfg, dict):
        return out
    for name, (read, where) in OPTIONS.items():
        value = cfg
        for part in where:
            value = value.get(part) if isinstance(value, dict) else None
        if value is None and name != "threshold":
            continue
        try:
            out[name] = read(value)
        except (TypeError, ValueError):
            continue
    rejects = cfg.get("rejects")
    if isinstance(rejects, str) and Path(rejects).is_file():
        out["rejects"] = Path(rejects)
    return out


def _from_markers(data_dir: Path, own_trims: dict[str, set[str]]) -> dict:
    votes: dict[str, Counter] = {}
    frames = data_dir / "frames"
    markers = sorted(frames.glob(f"*/{DONE}")) if frames.is_dir() else []
    for path in markers:
        if path.parent.name.startswith(TMP_MARK):  # staged or parked copies (`frames.recover_swaps`) do not vote
            continue
        done = read_json(path)
        if not isinstance(done, dict) or done.get("status") != "ok" or not isinstance(done.get("options"), dict):
            continue
        for name, text in done["options"].items():
            if name in OPTIONS and path.parent.name not in own_trims.get(name, ()):
                votes.setdefault(name, Counter())[str(text)] += 1
    out: dict = {}
    for name, counter in votes.items():
        try:
            out[name] = OPTIONS[name][0](counter.most_common(1)[0][0])
        except (TypeError, ValueError):
            continue
    return out


def recover(data_dir: Path) -> None:
    """Finish or undo the frame swaps a killed run left (`curate.frames.recover_swaps`) before options are read.

    Done under the dataset's run lock; when another run holds it, that run does it.
    """
    if not (Path(data_dir) / "frames").is_dir():
        return
    try:
        with run_lock(Path(data_dir)):
            recover_swaps(Path(data_dir) / "frames")
    except (LockError, OSError):
        pass


def curated_options(data_dir: Path, rows: Iterable = ()) -> dict:
    """The options ``data_dir`` (``ROOT/<dataset>``) was curated with, by CLI option name (`OPTIONS`, ``rejects``).

    Args:
        data_dir: the dataset's folder; nothing there yet gives {}.
        rows: the manifest rows (`curate.manifest.ManifestRow`): a row's own ``trim_start_s``/``trim_end_s`` is
            the manifest's, not an option, so its marker does not vote for the run's trims.

    Returns:
        Only the options found on disk; values typed as the CLI parses them.
    """
    own = {name: {r.video_id for r in rows if getattr(r, name, None) is not None}
           for name in ("trim_start_s", "trim_end_s")}
    return {**_from_config(Path(data_dir)), **_from_markers(Path(data_dir), own)}


def not_given(o: dict, manifest: Path, rows: Iterable = (), say: Callable[[str], None] | None = None) -> dict:
    """The CLI options `o` with each one not typed set to the value the dataset was curated with.

    ``--trim-s`` typed sets both trims, so neither is then taken from disk; another ``--detector`` typed takes its
    own default threshold.

    Args:
        o: the options by CLI name, with ``_given`` (the names typed on the command line; absent: all were, as
            when a config is built from Python) and ``root``.
        manifest: the manifest (its stem names the dataset).
        rows: its rows (`curated_options`).
        say: given one line naming the values taken from disk that differ from the defaults, if any.

    Returns:
        The options, without ``_given``.
    """
    from kbr.curate.config import DEFAULT_TRIM_S, default_kind

    o = dict(o)
    given = o.pop("_given", None)
    if given is None:
        return o
    data_dir = Path(o["root"]) / Path(manifest).stem
    recover(data_dir)
    stored = curated_options(data_dir, rows)
    if "trim_s" in given:  # it sets both trims
        stored = {k: v for k, v in stored.items() if k not in ("trim_start_s", "trim_end_s")}
    if "detector" in given and o["detector"] != stored.get("detector"):  # a threshold is its detector's
        stored.pop("threshold", None)
    kept = {k: v for k, v in stored.items() if k in o and k not in given}
    defaults = {"trim_start_s": DEFAULT_TRIM_S, "trim_end_s": DEFAULT_TRIM_S, "kind": default_kind(Path(manifest))}
    shown = [f"--{k.replace('_', '-')} {v}" for k, v in kept.items() if k != "rejects" and v != defaults.get(k, o[k])]
    if shown and say is not None and kept.get("kind") not in ("kitti", "mannequin"):  # (an import: refused next)
        say(f"using the frame options {data_dir} was curated with: {' '.join(shown)}")
    return {**o, **kept}
