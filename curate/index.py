"""Parquet schemas of the curated indexes (the contract `train/` reads) and their atomic writer.

Only pyarrow is imported here, so ``import curate.index`` is cheap for the training side.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

SCHEMA_VERSION = "1"

# Per-video part written by the frame stage; the index stage adds the manifest and split columns.
FRAME_PART = pa.schema([
    ("video_id", pa.string()),
    ("segment", pa.int32()),
    ("frame", pa.int64()),
    ("time_s", pa.float64()),
    ("path", pa.string()),
    ("width", pa.int32()),
    ("height", pa.int32()),
])

FRAMES = pa.schema([
    ("dataset", pa.string()),
    ("video_id", pa.string()),
    ("category", pa.string()),
    ("subcategory", pa.string()),
    ("segment", pa.int32()),
    ("frame", pa.int64()),
    ("time_s", pa.float64()),
    ("path", pa.string()),
    ("width", pa.int32()),
    ("height", pa.int32()),
    ("split", pa.string()),
    ("fx", pa.float64()),
    ("fy", pa.float64()),
    ("cx", pa.float64()),
    ("cy", pa.float64()),
    ("k1", pa.float64()),  # lens distortion (COLMAP's, normalised coordinates); never folded into K
    ("k2", pa.float64()),
    ("p1", pa.float64()),
    ("p2", pa.float64()),
])

VIDEOS = pa.schema([
    ("video_id", pa.string()),
    ("seq", pa.string()),
    ("url", pa.string()),
    ("path", pa.string()),
    ("category", pa.string()),
    ("subcategory", pa.string()),
    ("status", pa.string()),
    ("error", pa.string()),
    ("attempts", pa.int32()),
    ("duration_s", pa.float64()),
    ("fps", pa.float64()),
    ("width", pa.int32()),
    ("height", pa.int32()),
    ("vcodec", pa.string()),
    ("format_id", pa.string()),
    ("bytes", pa.int64()),
    ("sha256", pa.string()),
    ("downloader_version", pa.string()),
    ("trim_start_s", pa.float64()),
    ("trim_end_s", pa.float64()),
    ("n_frames", pa.int64()),
    ("fx", pa.float64()),
    ("fy", pa.float64()),
    ("cx", pa.float64()),
    ("cy", pa.float64()),
    ("k1", pa.float64()),
    ("k2", pa.float64()),
    ("p1", pa.float64()),
    ("p2", pa.float64()),
    ("camera_model", pa.string()),
    ("k_source", pa.string()),  # colmap, default or null
    ("k_status", pa.string()),  # the intrinsics stage's outcome (ok or why COLMAP was not accepted)
    ("k_error", pa.string()),
    ("k_registered", pa.int32()),
    ("ts_repaired", pa.bool_()),  # the decoder's timestamps were out of order and repaired (null: not extracted)
])

# CribsTV: one row per detected shot, kept or not, with the measurements behind its verdict.
SCENES = pa.schema([
    ("video_id", pa.string()),
    ("scene", pa.int32()),
    ("start_s", pa.float64()),
    ("end_s", pa.float64()),
    ("n_frames", pa.int64()),
    ("keep", pa.bool_()),
    ("reject_reason", pa.string()),  # short, static, blur, zoom, manual or null
    ("note", pa.string()),  # the reviewer's reason from the rejects file
    ("split", pa.string()),  # train / val for kept shots
    ("thumbnail", pa.string()),  # first-frame thumbnail, relative to the data root
    ("motion_px", pa.float64()),
    ("zoom_ratio", pa.float64()),
    ("zoom_inliers", pa.float64()),
    ("sharpness", pa.float64()),
    ("hint", pa.string()),  # a long shot: where a cut may have been missed and the --threshold to try
])

SPLITS = ("train", "val", "gap")


def index_dir(root: Path, dataset: str) -> Path:
    """The index folder of one curated dataset: ``<root>/<dataset>/index``."""
    return Path(root) / dataset / "index"


def write_table(table: pa.Table, path: Path) -> None:
    """Write `table` to `path` by temporary name, fsync and rename, then fsync the folder.

    Readers never see a half-written file, and after a power loss `path` is the old table or the new one.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        pq.write_table(table.replace_schema_metadata({**(table.schema.metadata or {}),
                                                      b"kbr_schema_version": SCHEMA_VERSION.encode()}), tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except BaseException:  # a full disk: no (zero-byte) temporary file stays behind
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    _fsync_dir(path.parent)  # the rename itself


GENERATION = b"kbr_index_generation"  # schema metadata: one id shared by the tables of one index build
CONFIG = b"kbr_config"  # schema metadata: the build's settings (``config.json``), JSON
CONFIG_KEY = "index_generation"  # config.json: the id of the build it belongs to


def _fsync_dir(folder: Path) -> None:
    try:  # (curate.util.fsync_dir; not imported, so this module needs pyarrow alone)
        dfd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def write_index(folder: Path, tables: dict[str, pa.Table], extra: dict[str, bytes] | None = None,
                config: dict | None = None) -> str:
    """Write the tables of one index build (``{"videos": t, "frames": t, ...}``) as a pair: all of them or none.

    Every table (and each `extra` file) is written to a temporary name and fsync'ed first; only when all are on
    disk are they renamed into place. A full disk (or any error) while writing leaves the previous files untouched
    and no temporary file behind. Each table carries the build's id in its schema metadata (`GENERATION`), so a
    reader can tell a matched pair (`index_problem`). `config`, the build's settings, goes into ``config.json``
    with the same id (``index_generation``) and into every table's metadata (`read_config` reads it from there).

    Returns:
        The build's generation id.
    """
    import json
    import uuid

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    generation = uuid.uuid4().hex
    settings: dict[bytes, bytes] = {}
    if config is not None:
        config = {**config, CONFIG_KEY: generation}
        settings[CONFIG] = json.dumps(config, sort_keys=True, default=str).encode()
        extra = {"config.json": (json.dumps(config, indent=2, sort_keys=True, default=str) + "\n").encode(),
                 **(extra or {})}
    done: list[tuple[Path, Path]] = []
    try:
        for name, table in tables.items():
            tmp = folder / f".tmp-{os.getpid()}-{name}.parquet"
            done.append((tmp, folder / f"{name}.parquet"))
            meta = {**(table.schema.metadata or {}), b"kbr_schema_version": SCHEMA_VERSION.encode(),
                    GENERATION: generation.encode(), **settings}
            pq.write_table(table.replace_schema_metadata(meta), tmp)
        for name, data in (extra or {}).items():
            tmp = folder / f".tmp-{os.getpid()}-{name}"
            done.append((tmp, folder / name))
            with open(tmp, "wb") as f:
                f.write(data)
        for tmp, _ in done:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    except BaseException:
        for tmp, _ in done:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, path in done:
        os.replace(tmp, path)
    _fsync_dir(folder)
    return generation


def index_problem(root: Path, dataset: str) -> str | None:
    """None when the index tables of a dataset belong to one build (or predate build ids), else why not."""
    import json

    folder = index_dir(root, dataset)
    seen = {}
    for name in ("videos", "frames", "scenes"):
        if (folder / f"{name}.parquet").is_file():
            try:
                meta = pq.read_schema(folder / f"{name}.parquet").metadata or {}
            except (OSError, pa.ArrowException) as e:
                return f"{folder / f'{name}.parquet'}: not a readable Parquet table ({type(e).__name__}): " \
                       "run `kbr curate index` to rebuild it"
            seen[f"{name}.parquet"] = meta.get(GENERATION)
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        config = None
    if seen and isinstance(config, dict) and CONFIG_KEY in config:  # (older builds did not stamp config.json)
        seen["config.json"] = str(config[CONFIG_KEY]).encode()
    ids = {g for g in seen.values() if g is not None}
    if len(ids) > 1 or (ids and None in seen.values()):
        return (f"{folder}: {', '.join(seen)} come from different index builds (a run "
                "was killed while renaming them): run `kbr curate index` to rebuild them")
    return None


def read_config(root: Path, dataset: str) -> dict | None:
    """The settings of the index build on disk: from ``videos.parquet`` (the tables), else ``config.json``."""
    import json

    folder = index_dir(root, dataset)
    try:
        text = (pq.read_schema(folder / "videos.parquet").metadata or {}).get(CONFIG)
        if text is not None:
            config = json.loads(text)
            return config if isinstance(config, dict) else None
    except (OSError, ValueError, pa.ArrowException):
        pass
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return config if isinstance(config, dict) else None


class IndexReadError(ValueError):
    """An index table that is not a readable Parquet file, or lacks a column; the message is one line."""


def read_index_table(path: Path, columns: list[str] | None = None) -> pa.Table:
    """The Parquet table at `path` (its `columns`), or :class:`IndexReadError` naming the file and what is wrong."""
    path = Path(path)
    try:
        names = pq.read_schema(path).names
        if missing := [c for c in (columns or ()) if c not in names]:
            raise IndexReadError(f"{path}: no column {missing[0]!r}: rebuild the index (`kbr curate index`)")
        return pq.read_table(path, columns=columns)
    except (OSError, ValueError, pa.ArrowException) as e:
        if isinstance(e, IndexReadError):
            raise
        why = (str(e).strip().splitlines() or [""])[0][:120]
        raise IndexReadError(f"{path}: not a readable Parquet table ({type(e).__name__}: {why}): rebuild the index "
                             "(`kbr curate index`)") from None


def read_frames(root: Path, dataset: str) -> pa.Table:
    """The frames index of one curated dataset."""
    return pq.read_table(index_dir(root, dataset) / "frames.parquet")


def read_videos(root: Path, dataset: str) -> pa.Table:
    """The videos index of one curated dataset."""
    return pq.read_table(index_dir(root, dataset) / "videos.parquet")
