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

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields
from pathlib import Path

import pyarrow.parquet as pq
from PIL import Image

from kbr.curate.assemble import build_index
from kbr.curate.config import IMPORT_KINDS, ConfigError, CurateConfig
from kbr.curate.download.fetch import verified
from kbr.curate.frames import DAMAGED, DONE, FrameParams, FrameTask, extract_video, recover_swaps
from kbr.curate.index import index_problem, read_config
from kbr.curate.manifest import ManifestRow
from kbr.curate.shots.detect import DetectParams, Thresholds
from kbr.curate.status import OK
from kbr.curate.util import atomic_write_json, read_json, run_lock, worker_count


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
    videos = pq.read_table(data_dir / "index" / "videos.parquet").to_pylist()
    return [ManifestRow(v["video_id"], v["category"], v["subcategory"] or "", v["url"],
                        Path(v["path"]) if v["path"] else None, v["seq"], v["trim_start_s"], v["trim_end_s"])
            for v in videos]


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


def verify_dataset(data_dir: Path, repair: bool = False, jobs: int = 2) -> dict:
    """Decode every indexed image of ``data_dir`` (``ROOT/<dataset>``); mark, and with `repair` redo, what fails.

    Returns:
        The report written to ``report/verify.json``: ``images`` (decoded), ``seconds``, ``bad``
        (``{video_id: {"images": n, "first": path, "why": text}}``), ``repaired`` (video ids), ``left``
        (``{video_id: why it is still damaged}``) and ``lines`` (what to print).

    Raises:
        VerifyError: not a curated dataset.
        curate.util.LockError: another run holds the dataset.
    """
    data_dir = Path(data_dir)
    index = data_dir / "index" / "frames.parquet"
    if not index.is_file():
        raise VerifyError(f"{data_dir}: no index/frames.parquet (pass ROOT/<dataset> of a curated dataset)")
    if (read_config(data_dir.parent, data_dir.name) or {}).get("kind") in IMPORTS:
        return _verify_import(data_dir, jobs)
    cfg = _config(data_dir)
    with run_lock(data_dir):
        recover_swaps(data_dir / "frames")  # a swap a killed run left half-way
        frames = pq.read_table(index)
        t0 = time.perf_counter()
        bad = check_images(cfg.root, frames, jobs)
        seconds = time.perf_counter() - t0
        for vid, images in bad.items():
            atomic_write_json(data_dir / "frames" / vid / DAMAGED, {"images": sorted(images), "why": images})
        marked = sorted({p.parent.name for p in (data_dir / "frames").glob(f"*/{DAMAGED}")})
        repaired, left = [], {}
        for vid in marked:
            why = _repair(cfg, vid) if repair else "marked: run `kbr curate verify --repair` or `kbr curate frames`"
            if why is None:
                repaired.append(vid)
            else:
                left[vid] = why
        unpaired = index_problem(cfg.root, cfg.dataset)  # tables of two builds (a kill between the renames)
        if bad or repaired or unpaired:
            build_index(_rows(data_dir), cfg)
    report = {"images": frames.num_rows, "seconds": round(seconds, 3), "repaired": repaired, "left": left,
              "bad": {vid: {"images": len(im), "first": min(im), "why": im[min(im)]} for vid, im in bad.items()}}
    n_bad = sum(len(im) for im in bad.values())
    lines = [f"verify: {frames.num_rows} images decoded in {seconds:.1f} s; "
             + (f"{n_bad} in {len(bad)} videos fail" if bad else "all good")]
    lines += [f"{vid}: {b['images']} images fail (first: {b['first']} {b['why']})" for vid, b in report["bad"].items()]
    lines += [f"{vid}: repaired (re-extracted from its source)" for vid in repaired]
    lines += [f"{vid}: still damaged: {why}" for vid, why in left.items()]
    lines += [f"{unpaired.split(': run ')[0]}: rebuilt"] if unpaired else []
    atomic_write_json(data_dir / "report" / "verify.json", report)
    return {**report, "lines": lines}


def run(data_dir: Path, repair: bool = False, jobs: int = 2) -> tuple[list[str], int]:
    """`verify_dataset` for the CLI: the lines to print and the exit status (0 good, 1 damage left, 2 refused)."""
    from kbr.curate.util import LockError

    try:
        report = verify_dataset(data_dir, repair=repair, jobs=jobs)
    except (VerifyError, LockError) as e:
        return [f"error: {e}"], 2
    return report["lines"], 1 if report["left"] else 0
