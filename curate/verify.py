"""``kbr curate verify ROOT/<dataset>``: decode every stored image, mark the videos whose images fail, repair them.

Reuse checks an image by ``stat`` alone (`curate.frames.verify`), so a JPEG cut in half stays ``ok``. This
decodes every image listed in ``index/frames.parquet`` (Pillow, on `jobs` threads; the decoders release the
GIL) and checks its size against the index. A video with images that fail gets ``frames/<id>/_damaged.json``
(`curate.frames.DAMAGED`): from then on the stat check fails too, the index lists the video as
``not_extracted`` with the reason, and the next frames run redoes it. With ``repair`` the videos whose source
still matches the checksum their frames were made from are re-extracted now (into staging, swapped in on
success); the others stay marked and the report says why. The index is rebuilt from the dataset's own
records and settings (``index/videos.parquet``, ``index/config.json``), and ``report/verify.json`` keeps the
outcome.
"""

from __future__ import annotations

import contextlib
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from kbr.curate.assemble import assemble, build_index
from kbr.curate.config import IMPORT_KINDS, ConfigError, CurateConfig
from kbr.curate.download.fetch import verified
from kbr.curate.frames import DAMAGED, DONE, FrameParams, FrameTask, extract_video, recover_swaps
from kbr.curate.index import IndexReadError, index_problem, read_config, read_index_table
from kbr.curate.manifest import ManifestRow
from kbr.curate.runlog import ffmpeg_log
from kbr.curate.shots.detect import DetectParams, Thresholds
from kbr.curate.status import OK
from kbr.curate.util import atomic_write_json, disk_error, read_json, run_lock, worker_count


class VerifyError(ValueError):
    """The folder is not a curated dataset, or its records cannot be read; one line."""


def decode_problem(path: Path, width: int | None = None, height: int | None = None) -> str | None:
    """None when the image at `path` decodes in full (at ``width`` x ``height`` when given), else why not."""
    try:
        with Image.open(path) as im:
            im.load()
            size = im.size
    except FileNotFoundError:
        return "missing"
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        return f"does not decode ({type(e).__name__}: {str(e)[:120]})"
    if width is not None and height is not None and size != (width, height):
        return f"is {size[0]}x{size[1]}, the index says {width}x{height}"
    return None


def check_images(root: Path, frames, jobs: int = 2) -> dict[str, dict[str, str]]:
    """``{video_id: {path: why}}`` of the images (rows of a frames table) that fail `decode_problem`."""
    rows = frames.select(["video_id", "path", "width", "height"]).to_pylist()
    with ThreadPoolExecutor(max_workers=worker_count(jobs, max(1, len(rows)))) as pool:  # never more than the CPUs
        problems = pool.map(lambda r: decode_problem(Path(root) / r["path"], r["width"], r["height"]), rows,
                            chunksize=64)
        bad: dict[str, dict[str, str]] = {}
        for r, why in zip(rows, problems):
            if why is not None:
                bad.setdefault(r["video_id"], {})[r["path"]] = why
    return bad


def _config(data_dir: Path) -> CurateConfig:
    """The dataset's own settings, from ``index/config.json`` (the fields that decide its index)."""
    d = read_config(data_dir.parent, data_dir.name)  # the build's own (its tables), config.json else
    if not isinstance(d, dict):
        raise VerifyError(f"{data_dir}: no readable index/config.json (is it a curated dataset, ROOT/<dataset>?)")
    keep = {f.name for f in fields(CurateConfig)} - {"root", "dataset", "download", "detect", "thresholds", "rejects",
                                                     "intrinsics", "ray"}
    rejects = Path(d["rejects"]) if isinstance(d.get("rejects"), str) and Path(d["rejects"]).is_file() else None
    try:
        return CurateConfig(root=data_dir.parent, dataset=data_dir.name, rejects=rejects,
                            detect=DetectParams(**d.get("detect", {})),
                            thresholds=Thresholds(**d.get("thresholds", {})),
                            **{k: v for k, v in d.items() if k in keep})
    except (ConfigError, TypeError) as e:
        raise VerifyError(f"{data_dir / 'index' / 'config.json'}: {e}") from None


def _rows(data_dir: Path) -> list[ManifestRow]:
    """The manifest rows as the index recorded them (each with its resolved trims)."""
    videos = read_index_table(data_dir / "index" / "videos.parquet").to_pylist()
    return [ManifestRow(v["video_id"], v["category"], v["subcategory"] or "", v["url"],
                        Path(v["path"]) if v["path"] else None, v["seq"], v["trim_start_s"], v["trim_end_s"])
            for v in videos]


def rows_ok(data_dir: Path) -> list[dict]:
    """The rows of ``index/videos.parquet`` whose status is ``ok`` (none when it cannot be read)."""
    try:
        return [r for r in read_index_table(data_dir / "index" / "videos.parquet", ["video_id", "status"]).to_pylist()
                if r["status"] == OK]
    except IndexReadError:
        return []


def _repair(cfg: CurateConfig, vid: str) -> str | None:
    """Re-extract one marked video when its source is good; None when repaired, else why not."""
    out_dir = cfg.data_dir / "frames" / vid
    done, rec = read_json(out_dir / DONE), read_json(cfg.videos_dir / f"{vid}.json")
    if not isinstance(done, dict) or not isinstance(done.get("params"), dict):
        return f"frames/{vid}/{DONE} is unreadable: run `kbr curate frames`"
    params = {**done["params"], "shots": tuple(tuple(s) for s in done["params"].get("shots", ()))}
    source = cfg.videos_dir / rec["file"] if isinstance(rec, dict) and rec.get("file") else None
    if (not isinstance(rec, dict) or rec.get("status") != OK or source is None or not verified(source, rec)
            or rec.get("sha256") != params.get("source_sha256")):
        return "its source is missing or changed since the frames were made: restore it and rerun"
    task = FrameTask(vid, source, cfg.root, out_dir, FrameParams(**params), cfg.seek, cfg.min_seek_gap_s,
                     cfg.encode_threads, tuple((done.get("options") or {}).items()))
    with ffmpeg_log(cfg.log_path):  # FFmpeg's messages: the run's log, as under `all`
        res = extract_video(task)
    return None if res["status"] == OK else f"re-extraction gave {res['status']}: {res['error']}"


IMPORTS = IMPORT_KINDS  # `kbr curate import`: images indexed in place (or JPEG copies), no sources


def _verify_import(data_dir: Path, jobs: int) -> dict:
    """`verify_dataset` for an imported dataset: decode and report; its images are the source, nothing to redo."""
    kind = read_config(data_dir.parent, data_dir.name)["kind"]
    with run_lock(data_dir):
        frames = pq.read_table(data_dir / "index" / "frames.parquet")
        t0 = time.perf_counter()
        bad = check_images(data_dir.parent, frames, jobs)
        seconds = time.perf_counter() - t0
    left = {vid: f"rerun `kbr curate import {kind} ...`: damaged JPEG copies are made again, a damaged source "
            "image must be restored" for vid in bad}
    report = {"images": frames.num_rows, "seconds": round(seconds, 3), "repaired": [], "left": left,
              "bad": {vid: {"images": len(im), "first": min(im), "why": im[min(im)]} for vid, im in bad.items()}}
    n_bad = sum(len(im) for im in bad.values())
    lines = [f"verify: {frames.num_rows} images decoded in {seconds:.1f} s; "
             + (f"{n_bad} in {len(bad)} videos fail" if bad else "all good")]
    lines += [f"{vid}: {b['images']} images fail (first: {b['first']} {b['why']}); {left[vid]}"
              for vid, b in report["bad"].items()]
    return {**report, "lines": lines}


def _differs(disk: pa.Table | None, records: pa.Table, name: str) -> str | None:
    """How the index table on disk differs from the one its records give (None: the same)."""
    if disk is None:
        return None
    if missing := [c for c in records.column_names if c not in disk.column_names]:
        return f"index/{name}.parquet has no column {missing[0]!r}"
    if disk.num_rows != records.num_rows:
        return f"index/{name}.parquet has {disk.num_rows} rows, the committed records {records.num_rows}"
    disk = disk.select(records.column_names)
    for col in records.column_names:
        a, b = disk.column(col).to_pylist(), records.column(col).to_pylist()
        if a != b:
            i = next(i for i, (x, y) in enumerate(zip(a, b)) if x != y)
            return f"index/{name}.parquet row {i + 1}: {col} is {a[i]!r}, the committed records say {b[i]!r}"
    return None


def _write(problems: list[str], what: str, fn, *args) -> bool:
    """Run a write; a full or failing disk is one line in `problems` (False), never a traceback."""
    try:
        fn(*args)
        return True
    except OSError as e:
        if not disk_error(e):
            raise
        problems.append(f"{what} could not be written ({e.strerror or e}): free space and rerun `kbr curate verify`")
        return False


def _writable(data_dir: Path) -> bool:
    return os.access(data_dir, os.W_OK) and os.access(data_dir / "frames", os.W_OK)


def verify_dataset(data_dir: Path, repair: bool = False, jobs: int = 2) -> dict:
    """Decode every indexed image of ``data_dir`` (``ROOT/<dataset>``); mark, and with `repair` redo, what fails.

    The images checked are those the committed records list (each video's part file), so a row dropped from
    ``index/frames.parquet`` by hand is checked all the same; an index table that differs from its records (a row
    dropped, a column dropped, paths swapped, not Parquet at all) is said and rebuilt. A read-only dataset is
    checked without the lock and without writing anything; a full disk is one line per write that failed.

    Returns:
        The report written to ``report/verify.json``: ``images`` (decoded), ``seconds``, ``bad``
        (``{video_id: {"images": n, "first": path, "why": text}}``), ``repaired`` (video ids), ``left``
        (``{video_id: why it is still damaged}``), ``problems`` (what else is wrong: an index that differs, a write
        that failed) and ``lines`` (what to print).

    Raises:
        VerifyError: not a curated dataset, or its ``index/videos.parquet`` cannot be read.
        curate.util.LockError: another run holds the dataset.
    """
    data_dir = Path(data_dir)
    index = data_dir / "index" / "frames.parquet"
    if not index.is_file():
        raise VerifyError(f"{data_dir}: no index/frames.parquet (pass ROOT/<dataset> of a curated dataset)")
    if (read_config(data_dir.parent, data_dir.name) or {}).get("kind") in IMPORTS:
        return _verify_import(data_dir, jobs)
    cfg = _config(data_dir)
    writable = _writable(data_dir)
    problems: list[str] = []
    with run_lock(data_dir) if writable else contextlib.nullcontext():
        if writable:
            recover_swaps(data_dir / "frames")  # a swap a killed run left half-way
        try:
            rows = _rows(data_dir)
        except IndexReadError as e:
            raise VerifyError(f"{e}; its manifest rows are needed to check the rest") from None
        videos, frames, scenes = assemble(rows, cfg)  # what the committed records say
        try:
            on_disk = read_index_table(index)
        except IndexReadError as e:
            on_disk, differs = None, str(e).split(": rebuild")[0]
        else:
            differs = _differs(on_disk, frames, "frames")
        t0 = time.perf_counter()
        bad = check_images(cfg.root, frames, jobs)
        seconds = time.perf_counter() - t0
        marked = set()
        for vid, images in bad.items():
            if writable and _write(problems, f"frames/{vid}/{DAMAGED}", atomic_write_json,
                                   data_dir / "frames" / vid / DAMAGED, {"images": sorted(images), "why": images}):
                marked.add(vid)
        if writable:
            marked |= {p.parent.name for p in (data_dir / "frames").glob(f"*/{DAMAGED}")}
        repaired, left = [], {vid: "could not be marked: it stays in the index as it is" for vid in bad}
        for vid in sorted(marked):
            why = _repair(cfg, vid) if repair else "marked: run `kbr curate verify --repair` or `kbr curate frames`"
            if why is None:
                repaired.append(vid)
                left.pop(vid, None)
            else:
                left[vid] = why
        was_ok = {r["video_id"] for r in rows_ok(data_dir)}  # ok in the index, not by its records (folders swapped)
        for v in videos.to_pylist():
            if v["video_id"] in was_ok and v["status"] != OK and v["video_id"] not in left:
                left[v["video_id"]] = f"{v['status']} by its records: {v['error']}"
        unpaired = index_problem(cfg.root, cfg.dataset)  # tables of two builds (a kill between the renames)
        rebuilt = False
        if writable and (bad or repaired or unpaired or differs):
            rebuilt = _write(problems, f"the index under {data_dir / 'index'}", build_index, rows, cfg)
        notes = [f"{differs}: rebuilt from the committed records"] if differs and rebuilt and not unpaired else []
        if differs and not rebuilt:
            problems.append(f"{differs}: not rebuilt")
        if unpaired and not rebuilt:
            problems.append(f"{unpaired.split(': run ')[0]}: not rebuilt")
    report = {"images": frames.num_rows, "seconds": round(seconds, 3), "repaired": repaired, "left": left,
              "bad": {vid: {"images": len(im), "first": min(im), "why": im[min(im)]} for vid, im in bad.items()},
              "problems": problems}
    n_bad = sum(len(im) for im in bad.values())
    good = not bad and not differs
    lines = [f"verify: {frames.num_rows} images decoded in {seconds:.1f} s; "
             + (f"{n_bad} in {len(bad)} videos fail" if bad else "all good" if good else "all decode")]
    lines += [f"{vid}: {b['images']} images fail (first: {b['first']} {b['why']})" for vid, b in report["bad"].items()]
    lines += [f"{vid}: repaired (re-extracted from its source)" for vid in repaired]
    lines += [f"{vid}: still damaged: {why}" for vid, why in left.items()]
    lines += [f"{unpaired.split(': run ')[0]}: rebuilt"] if unpaired and rebuilt else []
    if writable:
        _write(problems, "report/verify.json", atomic_write_json, data_dir / "report" / "verify.json", report)
    lines += notes + [p for p in problems if p not in lines]
    lines += [] if writable else [f"{data_dir} is read-only: checked only, nothing marked or rebuilt"]
    return {**report, "lines": lines}


def run(data_dir: Path, repair: bool = False, jobs: int = 2) -> tuple[list[str], int]:
    """`verify_dataset` for the CLI: the lines to print and the exit status (0 good, 1 damage left, 2 refused)."""
    from kbr.curate.util import LockError

    try:
        report = verify_dataset(data_dir, repair=repair, jobs=jobs)
    except (VerifyError, LockError) as e:
        return [f"error: {e}"], 2
    return report["lines"], 1 if report["left"] or report.get("problems") else 0
