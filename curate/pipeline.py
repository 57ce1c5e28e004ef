"""The curate stages over a manifest: download -> frames -> index, each a per-video worker run in a pool.

Each worker takes one task and returns a status dict; failures are values, never exceptions that stop
the run. Every stage reads only what earlier stages committed to disk, so any stage can be rerun alone
and a killed run resumes where it stopped.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from curate.download import DownloadOptions, DownloadTask, fetch_video, invalidate
from curate.frames import DONE, PART, FrameParams, FrameTask, extract_video
from curate.index import FRAMES, VIDEOS, index_dir, write_table
from curate.manifest import ManifestRow
from curate.sampling import assign_splits
from curate.status import OK
from curate.util import atomic_write_json, read_json, sweep_tmp

console = Console(stderr=True)


@dataclass(frozen=True)
class CurateConfig:
    """A whole curate run; saved resolved beside the index as ``index/config.json``."""

    root: Path = Path("data")
    dataset: str = "slowtv"
    jobs: int = 1
    fps: str = "10"
    keep: int = 100
    every: int = 250
    trim_start_s: float = 300.0  # rows with their own trim_start_s / trim_end_s keep them
    trim_end_s: float = 300.0
    image_format: str = "jpg"
    jpeg_quality: int = 95
    val_frac: float = 0.9
    split_gap: int = 100
    seek: bool = True
    min_seek_gap_s: float = 5.0
    encode_threads: int = 2
    download: DownloadOptions = field(default_factory=DownloadOptions)

    @property
    def data_dir(self) -> Path:
        return self.root / self.dataset

    @property
    def videos_dir(self) -> Path:
        return self.data_dir / "videos"

    def frame_params(self, row: ManifestRow, sha256: str) -> FrameParams:
        start = self.trim_start_s if row.trim_start_s is None else row.trim_start_s
        end = self.trim_end_s if row.trim_end_s is None else row.trim_end_s
        return FrameParams(fps=str(self.fps), keep=self.keep, every=self.every, trim_start_s=str(start),
                           trim_end_s=str(end), image_format=self.image_format, jpeg_quality=self.jpeg_quality,
                           source_sha256=sha256)


def run_pool(fn: Callable[[object], dict], tasks: list, jobs: int, label: str) -> list[dict]:
    """Run `fn` over `tasks` (in-process for jobs=1, else a process pool) under a progress bar.

    Returns the results in task order.
    """
    results: list[dict | None] = [None] * len(tasks)
    columns = (TextColumn(f"[bold]{label:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.description}"))
    with Progress(*columns, console=console, transient=False, disable=not tasks) as bar:
        job = bar.add_task("", total=len(tasks))
        if jobs <= 1 or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                results[i] = fn(task)
                bar.update(job, advance=1, description=_describe(results[i]))
        else:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update(job, advance=1, description=_describe(results[futures[fut]]))
    return results  # type: ignore[return-value]


def _describe(result: dict) -> str:
    return f"{result['video_id']}: {result['status']}"


def download_stage(rows: list[ManifestRow], cfg: CurateConfig) -> list[dict]:
    cfg.videos_dir.mkdir(parents=True, exist_ok=True)
    tasks = [DownloadTask(row, cfg.videos_dir, cfg.download) for row in rows]
    return run_pool(fetch_video, tasks, cfg.jobs, "download")


def _frame_task(row: ManifestRow, rec: dict, cfg: CurateConfig) -> FrameTask:
    return FrameTask(row.video_id, cfg.videos_dir / rec["file"], cfg.root, cfg.data_dir / "frames" / row.video_id,
                     cfg.frame_params(row, rec.get("sha256", "")), cfg.seek, cfg.min_seek_gap_s, cfg.encode_threads)


def frames_stage(rows: list[ManifestRow], cfg: CurateConfig) -> list[dict]:
    """Extract frames for every row whose download is ``ok``; other rows are left as they are."""
    todo = []
    for row in rows:
        rec = read_json(cfg.videos_dir / f"{row.video_id}.json") or {}
        if rec.get("status") == OK:
            todo.append(_frame_task(row, rec, cfg))
    results = run_pool(extract_video, todo, cfg.jobs, "frames")
    for res in results:
        if res["status"] == "corrupt":
            invalidate(cfg.videos_dir, res["video_id"], res["status"], res["error"])
    return results


def _video_row(row: ManifestRow, rec: dict, done: dict | None, cfg: CurateConfig, key: str | None) -> dict:
    status, error = rec.get("status", "not_downloaded"), rec.get("error")
    if status == OK:
        if not done:
            status, error = "not_extracted", "download ok, frames not extracted yet"
        elif done.get("key") != key:
            status, error = "stale", "frames were made with other parameters: run `kbr curate frames`"
        else:
            status, error = done["status"], done["error"]
    params = cfg.frame_params(row, "")
    return {
        "video_id": row.video_id, "seq": row.seq, "url": row.url, "path": str(row.path) if row.path else None,
        "category": row.category, "subcategory": row.subcategory, "status": status, "error": error,
        "attempts": rec.get("attempts", 0), "duration_s": rec.get("duration_s"), "fps": rec.get("fps"),
        "width": rec.get("width"), "height": rec.get("height"), "vcodec": rec.get("vcodec"),
        "format_id": rec.get("format_id"), "bytes": rec.get("bytes"), "sha256": rec.get("sha256"),
        "downloader_version": rec.get("downloader_version"), "trim_start_s": float(params.trim_start_s),
        "trim_end_s": float(params.trim_end_s), "n_frames": done["n_frames"] if status == OK else 0,
        "fx": None, "fy": None, "cx": None, "cy": None, "k_source": None,
    }


def _frame_rows(part: pa.Table, row: ManifestRow, vrow: dict, cfg: CurateConfig) -> pa.Table:
    part = part.sort_by([("frame", "ascending")])
    n = part.num_rows
    cols = {name: part.column(name) for name in part.column_names}
    const = {"dataset": cfg.dataset, "category": row.category, "subcategory": row.subcategory,
             "fx": vrow["fx"], "fy": vrow["fy"], "cx": vrow["cx"], "cy": vrow["cy"]}
    for name, value in const.items():
        cols[name] = pa.array([value] * n, FRAMES.field(name).type)
    cols["split"] = pa.array(assign_splits(n, cfg.val_frac, cfg.split_gap), pa.string())
    return pa.table({f.name: cols[f.name].cast(f.type) for f in FRAMES}, schema=FRAMES)


def index_stage(rows: list[ManifestRow], cfg: CurateConfig) -> tuple[pa.Table, pa.Table]:
    """Gather every row's committed records into ``index/videos.parquet`` and ``index/frames.parquet``."""
    vrows, parts = [], []
    for row in rows:
        rec = read_json(cfg.videos_dir / f"{row.video_id}.json") or {}
        frames_dir = cfg.data_dir / "frames" / row.video_id
        done = read_json(frames_dir / DONE)
        key = cfg.frame_params(row, rec.get("sha256", "")).key() if rec.get("status") == OK else None
        vrow = _video_row(row, rec, done, cfg, key)
        vrows.append(vrow)
        if vrow["status"] == OK:
            parts.append(_frame_rows(pq.read_table(frames_dir / PART), row, vrow, cfg))
    videos = pa.Table.from_pylist(vrows, schema=VIDEOS)
    frames = pa.concat_tables(parts) if parts else FRAMES.empty_table()
    out = index_dir(cfg.root, cfg.dataset)
    write_table(videos, out / "videos.parquet")
    write_table(frames, out / "frames.parquet")
    atomic_write_json(out / "config.json", config_dict(cfg))
    return videos, frames


def config_dict(cfg: CurateConfig) -> dict:
    d = asdict(cfg)
    d["root"] = str(cfg.root)
    d["argv"] = sys.argv
    return json.loads(json.dumps(d, default=str))


def run(rows: list[ManifestRow], cfg: CurateConfig, stages: Iterable[str]) -> tuple[pa.Table, pa.Table]:
    """Run the named stages in pipeline order, then always rebuild the index (it is cheap)."""
    stages = set(stages)
    for folder in (cfg.videos_dir, index_dir(cfg.root, cfg.dataset), cfg.data_dir / "report"):
        sweep_tmp(folder)  # leftovers of a killed run; frame folders are swept per video
    if "download" in stages:
        download_stage(rows, cfg)
    if "frames" in stages:
        frames_stage(rows, cfg)
    return index_stage(rows, cfg)
