"""The curate stages over a manifest: download -> [shots] -> frames -> [intrinsics] -> index, per-video workers.

Each worker takes one task and returns a status dict; failures are values, never exceptions that stop
the run. Every stage reads only what earlier stages committed to disk, so any stage can be rerun alone
and a killed run resumes where it stopped.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from curate.camera import DISTORTION, scale_intrinsics
from curate.contact import write_html, write_png
from curate.download import DownloadOptions, DownloadTask, fetch_video, invalidate
from curate.executor import RayOptions, console, make_executor
from curate.frames import DONE, PART, FrameParams, FrameTask, extract_video
from curate.index import FRAMES, SCENES, VIDEOS, index_dir, write_table
from curate.intrinsics import IntrinsicsParams, IntrinsicsTask, estimate_video, read_frames, read_result
from curate.manifest import ManifestRow
from curate.sampling import assign_shot_splits, assign_splits
from curate.scenes import DetectParams, ShotTask, Thresholds, detect_video
from curate.shots import decide, kept_bounds, read_rejects, unknown_rejects
from curate.status import OK, RERUN
from curate.util import atomic_write_json, read_json, sweep_tmp

CRIBS_K = (650.0, 650.0, 640.0, 360.0, 1280, 720)  # fx, fy, cx, cy at width, height: CribsTV's fixed camera


@dataclass(frozen=True)
class CurateConfig:
    """A whole curate run; saved resolved beside the index as ``index/config.json``."""

    root: Path = Path("data")
    dataset: str = "slowtv"
    kind: str = "slowtv"  # or "cribstv": shots instead of trim + 100-of-250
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
    detect: DetectParams = field(default_factory=DetectParams)
    thresholds: Thresholds = field(default_factory=Thresholds)
    rejects: Path | None = None
    shot_train_frac: float = 0.95
    intrinsics: IntrinsicsParams = field(default_factory=IntrinsicsParams)
    keep_workspace: bool = False
    executor: str = "local"  # or "ray" (`curate.executor`); jobs applies to local only
    worker_retries: int = 3  # re-runs of a video whose worker process died
    ray: RayOptions = field(default_factory=RayOptions)

    @property
    def data_dir(self) -> Path:
        return self.root / self.dataset

    @property
    def videos_dir(self) -> Path:
        return self.data_dir / "videos"

    @property
    def contact_dir(self) -> Path:
        return self.data_dir / "report" / "contact"

    def frame_params(self, row: ManifestRow, sha256: str, shots: tuple = ()) -> FrameParams:
        common = {"fps": str(self.fps), "image_format": self.image_format, "jpeg_quality": self.jpeg_quality,
                  "source_sha256": sha256}
        if self.kind == "cribstv":
            return FrameParams(kind="cribstv", trim_start_s="0", trim_end_s="0", keep=1, every=1, shots=shots,
                               shot_margin_s=self.detect.margin_s, **common)
        start = self.trim_start_s if row.trim_start_s is None else row.trim_start_s
        end = self.trim_end_s if row.trim_end_s is None else row.trim_end_s
        return FrameParams(keep=self.keep, every=self.every, trim_start_s=str(start), trim_end_s=str(end), **common)

    def shot_task(self, row: ManifestRow, rec: dict) -> ShotTask:
        params = replace(self.detect, source_sha256=rec.get("sha256", ""))
        return ShotTask(row.video_id, self.videos_dir / rec["file"], self.data_dir / "scenes" / f"{row.video_id}.json",
                        self.contact_dir / row.video_id, params)


@dataclass
class Plan:
    """What is known about one row from disk: its records and, when it can be extracted, its frame params."""

    row: ManifestRow
    rec: dict
    status: str
    error: str | None
    params: FrameParams | None = None
    shots: list[dict] = field(default_factory=list)  # CribsTV: detected shots with keep / reject_reason


def plan(row: ManifestRow, cfg: CurateConfig, rejects: dict) -> Plan:
    rec = read_json(cfg.videos_dir / f"{row.video_id}.json") or {}
    status = rec.get("status", "not_downloaded")
    if status != OK:
        return Plan(row, rec, status, rec.get("error"))
    if cfg.kind != "cribstv":
        return Plan(row, rec, OK, None, cfg.frame_params(row, rec.get("sha256", "")))
    task = cfg.shot_task(row, rec)
    found = read_json(task.out)
    if not found or found.get("key") != task.params.key():
        return Plan(row, rec, "not_detected", "shots not detected yet (or with other settings): run `kbr curate "
                    "scenes`")
    if found["status"] != OK:
        return Plan(row, rec, found["status"], found["error"])
    shots = decide(row.video_id, found["shots"], cfg.thresholds, rejects)
    return Plan(row, rec, OK, None, cfg.frame_params(row, rec.get("sha256", ""), kept_bounds(shots)), shots)


def plans(rows: list[ManifestRow], cfg: CurateConfig, warn: bool = False) -> list[Plan]:
    rejects = read_rejects(cfg.rejects) if cfg.rejects and cfg.kind == "cribstv" else {}
    out = [plan(row, cfg, rejects) for row in rows]
    if rejects and warn:
        for msg in unknown_rejects(rejects, {p.row.video_id: len(p.shots) for p in out if p.shots}):
            console.print(f"[yellow]warning: {msg}")
    return out


def run_pool(fn: Callable[[object], dict], tasks: list, ex, label: str) -> list[dict]:
    """Run `fn` over `tasks` on executor `ex` under a progress bar that advances as each task finishes.

    Returns the results in task order.
    """
    results: list[dict | None] = [None] * len(tasks)
    columns = (TextColumn(f"[bold]{label:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.description}"))
    with Progress(*columns, console=console, transient=False, disable=not tasks) as bar:
        job = bar.add_task("", total=len(tasks))
        for i, res in ex.map(fn, tasks, label):
            results[i] = res
            bar.update(job, advance=1, description=_describe(res))
    return results  # type: ignore[return-value]


def _mark(path: Path, res: dict, record: dict) -> None:
    """Commit an executor-made failure (`RERUN`: the worker died or raised) where the stage keeps its records."""
    atomic_write_json(path, {**record, "status": res["status"], "error": res["error"]})


def _describe(result: dict) -> str:
    return f"{result['video_id']}: {result['status']}"


def download_stage(rows: list[ManifestRow], cfg: CurateConfig, ex) -> list[dict]:
    """Fetch every row; all workers share the executor's download limiter."""
    cfg.videos_dir.mkdir(parents=True, exist_ok=True)
    limiter = ex.limiter() if any(row.url for row in rows) else None
    tasks = [DownloadTask(row, cfg.videos_dir, cfg.download, limiter) for row in rows]
    results = run_pool(fetch_video, tasks, ex, "download")
    if limiter is not None:
        atomic_write_json(cfg.data_dir / "report" / "downloads.json", download_report(limiter.stats(), cfg))
    for task, res in zip(tasks, results):
        if res["status"] not in RERUN:
            continue
        rec_path = cfg.videos_dir / f"{task.video_id}.json"
        prev = read_json(rec_path) or {}
        if prev.get("status") != OK:  # retried by the next run, like any transient failure
            _mark(rec_path, res, {**prev, "video_id": task.video_id})
    return results


def download_report(stats: dict, cfg: CurateConfig) -> dict:
    """What the shared limiter saw this run: every download start (s after the first) and the budget."""
    starts = sorted(stats["starts"])
    return {"limits": asdict(cfg.download.limits), "executor": cfg.executor, "n_starts": len(starts),
            "starts_s": [round(t - starts[0], 4) for t in starts]}


def scenes_stage(rows: list[ManifestRow], cfg: CurateConfig, ex) -> list[dict]:
    """CribsTV: detect and measure the shots of every downloaded video."""
    tasks = []
    for row in rows:
        rec = read_json(cfg.videos_dir / f"{row.video_id}.json") or {}
        if rec.get("status") == OK:
            tasks.append(cfg.shot_task(row, rec))
    results = _run_decoding(detect_video, tasks, cfg, ex, "shots")
    for task, res in zip(tasks, results):
        if res["status"] in RERUN:  # detect_video redoes it next run
            _mark(task.out, res, {"key": task.params.key(), "shots": []})
    return results


def frames_stage(rows: list[ManifestRow], cfg: CurateConfig, ex) -> list[dict]:
    """Extract frames for every row that can be (downloaded, and for CribsTV with detected shots)."""
    todo = [FrameTask(p.row.video_id, cfg.videos_dir / p.rec["file"], cfg.root,
                      cfg.data_dir / "frames" / p.row.video_id, p.params, cfg.seek, cfg.min_seek_gap_s,
                      cfg.encode_threads) for p in plans(rows, cfg) if p.params is not None]
    results = _run_decoding(extract_video, todo, cfg, ex, "frames")
    for task, res in zip(todo, results):
        if res["status"] in RERUN:  # extract_video redoes it next run; the index shows why it is missing
            _mark(task.out_dir / DONE, res, {"key": task.params.key(), "n_frames": 0})
    return results


def intrinsics_stage(rows: list[ManifestRow], cfg: CurateConfig, ex) -> list[dict]:
    """COLMAP intrinsics for every video whose frames are extracted with the current parameters.

    A lost worker stores nothing: the video keeps its default K and is tried again by the next run.
    """
    tasks = []
    for p in plans(rows, cfg):
        done = read_json(cfg.data_dir / "frames" / p.row.video_id / DONE)
        if p.params is None or not done or done.get("key") != p.params.key() or done["status"] != OK:
            continue
        frames, width, height = read_frames(cfg.root, cfg.dataset, p.row.video_id)
        fallback = default_k(cfg, width, height)
        tasks.append(IntrinsicsTask(p.row.video_id, cfg.root, cfg.dataset, tuple(frames), width, height,
                                    fallback[:4] if fallback[4] else None, cfg.intrinsics, cfg.keep_workspace,
                                    threads=ex.threads("colmap")))
    return run_pool(estimate_video, tasks, ex, "colmap")


def _run_decoding(fn: Callable[[object], dict], tasks: list, cfg: CurateConfig, ex, label: str) -> list[dict]:
    """A stage that decodes videos: a file found corrupt there is invalidated so the next run fetches it again."""
    results = run_pool(fn, tasks, ex, label)
    for res in results:
        if res["status"] == "corrupt":
            invalidate(cfg.videos_dir, res["video_id"], res["status"], res["error"])
    return results


def default_k(cfg: CurateConfig, width: int | None, height: int | None) -> tuple:
    """(fx, fy, cx, cy, k_source) at the stored size: CribsTV's fixed camera, else unknown (nulls)."""
    if cfg.kind != "cribstv" or not width or not height:
        return None, None, None, None, None
    fx, fy, cx, cy, w0, h0 = CRIBS_K
    return fx * width / w0, fy * height / h0, cx * width / w0, cy * height / h0, "default"


def camera(cfg: CurateConfig, video_id: str, width: int | None, height: int | None) -> dict:
    """K at the stored size and its provenance: an accepted COLMAP result, else the dataset default (or nulls)."""
    fx, fy, cx, cy, source = default_k(cfg, width, height)
    cam = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "k_source": source, "camera_model": None,
           "k_status": None, "k_error": None, "k_registered": None, **dict.fromkeys(DISTORTION)}
    res = read_result(cfg.root, cfg.dataset, video_id)
    if not res or not width or not height:
        return cam
    cam.update(k_status=res.get("status"), k_error=res.get("error"), k_registered=res.get("n_registered"))
    if res.get("status") == OK and res.get("k_source") == "colmap":
        k = scale_intrinsics(res, (res["width"], res["height"]), (width, height))
        cam.update({name: k[name] for name in ("fx", "fy", "cx", "cy", "camera_model", *DISTORTION)},
                   k_source="colmap")
    return cam


def _video_row(p: Plan, done: dict | None, cfg: CurateConfig) -> dict:
    row, rec = p.row, p.rec
    status, error = p.status, p.error
    if status == OK:
        if not done:
            status, error = "not_extracted", "download ok, frames not extracted yet"
        elif done.get("key") != p.params.key():
            status, error = "stale", "frames were made with other parameters: run `kbr curate frames`"
        else:
            status, error = done["status"], done["error"]
    params = p.params or cfg.frame_params(row, "")
    cam = camera(cfg, row.video_id, rec.get("width"), rec.get("height"))
    return {
        "video_id": row.video_id, "seq": row.seq, "url": row.url, "path": str(row.path) if row.path else None,
        "category": row.category, "subcategory": row.subcategory, "status": status, "error": error,
        "attempts": rec.get("attempts", 0), "duration_s": rec.get("duration_s"), "fps": rec.get("fps"),
        "width": rec.get("width"), "height": rec.get("height"), "vcodec": rec.get("vcodec"),
        "format_id": rec.get("format_id"), "bytes": rec.get("bytes"), "sha256": rec.get("sha256"),
        "downloader_version": rec.get("downloader_version"), "trim_start_s": float(params.trim_start_s),
        "trim_end_s": float(params.trim_end_s), "n_frames": done["n_frames"] if status == OK else 0, **cam,
    }


def _shot_splits(p: Plan, cfg: CurateConfig) -> dict[int, str]:
    kept = [s["scene"] for s in p.shots if s["keep"]]
    return dict(zip(kept, assign_shot_splits(len(kept), cfg.shot_train_frac)))


def _frame_rows(part: pa.Table, p: Plan, vrow: dict, cfg: CurateConfig) -> pa.Table:
    part = part.sort_by([("frame", "ascending")])
    n = part.num_rows
    cols = {name: part.column(name) for name in part.column_names}
    const = {"dataset": cfg.dataset, "category": p.row.category, "subcategory": p.row.subcategory,
             **{k: vrow[k] for k in ("fx", "fy", "cx", "cy", *DISTORTION)}}
    for name, value in const.items():
        cols[name] = pa.array([value] * n, FRAMES.field(name).type)
    if cfg.kind == "cribstv":
        by_shot = _shot_splits(p, cfg)
        splits = [by_shot[s] for s in cols["segment"].to_pylist()]
    else:
        splits = assign_splits(n, cfg.val_frac, cfg.split_gap)
    cols["split"] = pa.array(splits, pa.string())
    return pa.table({f.name: cols[f.name].cast(f.type) for f in FRAMES}, schema=FRAMES)


def _scene_rows(p: Plan, part: pa.Table | None, cfg: CurateConfig) -> list[dict]:
    counts: dict[int, int] = {}
    if part is not None:
        for seg in part.column("segment").to_pylist():
            counts[seg] = counts.get(seg, 0) + 1
    splits = _shot_splits(p, cfg)
    thumbs = (cfg.contact_dir / p.row.video_id).relative_to(cfg.root)
    return [{"video_id": p.row.video_id, "scene": s["scene"], "start_s": s["start_s"], "end_s": s["end_s"],
             "n_frames": counts.get(s["scene"], 0), "keep": s["keep"], "reject_reason": s["reject_reason"],
             "note": s["note"], "split": splits.get(s["scene"]),
             "thumbnail": (thumbs / s["thumbnail"]).as_posix() if s["thumbnail"] else None,
             "motion_px": s["motion_px"], "zoom_ratio": s["zoom_ratio"], "zoom_inliers": s["zoom_r2"],
             "sharpness": float(np.median(s["sharpness"])) if s["sharpness"] else None} for s in p.shots]


def index_stage(rows: list[ManifestRow], cfg: CurateConfig) -> tuple[pa.Table, pa.Table, pa.Table | None]:
    """Gather every row's committed records into ``index/{videos,frames}.parquet`` (+ ``scenes`` for CribsTV)."""
    vrows, parts, scenes = [], [], []
    for p in plans(rows, cfg, warn=True):
        frames_dir = cfg.data_dir / "frames" / p.row.video_id
        vrow = _video_row(p, read_json(frames_dir / DONE), cfg)
        vrows.append(vrow)
        part = None
        if vrow["status"] == OK:
            part = pq.read_table(frames_dir / PART)
            parts.append(_frame_rows(part, p, vrow, cfg))
        if p.shots:
            scenes += _scene_rows(p, part, cfg)
            write_html(p.row.video_id, p.shots, cfg.contact_dir)
            write_png(p.row.video_id, p.shots, cfg.contact_dir)
    videos = pa.Table.from_pylist(vrows, schema=VIDEOS)
    frames = pa.concat_tables(parts) if parts else FRAMES.empty_table()
    out = index_dir(cfg.root, cfg.dataset)
    write_table(videos, out / "videos.parquet")
    write_table(frames, out / "frames.parquet")
    scene_table = None
    if cfg.kind == "cribstv":
        scene_table = pa.Table.from_pylist(scenes, schema=SCENES)
        write_table(scene_table, out / "scenes.parquet")
    atomic_write_json(out / "config.json", config_dict(cfg))
    return videos, frames, scene_table


def config_dict(cfg: CurateConfig) -> dict:
    d = asdict(cfg)
    d["root"] = str(cfg.root)
    d["argv"] = sys.argv
    return json.loads(json.dumps(d, default=str))


STAGES = {"download": download_stage, "scenes": scenes_stage, "frames": frames_stage,
          "intrinsics": intrinsics_stage}


def run(rows: list[ManifestRow], cfg: CurateConfig, stages: Iterable[str]) -> tuple[pa.Table, pa.Table,
                                                                                  pa.Table | None]:
    """Run the named stages in pipeline order, then always rebuild the index (it is cheap)."""
    stages = set(stages)
    for folder in (cfg.videos_dir, index_dir(cfg.root, cfg.dataset), cfg.data_dir / "report"):
        sweep_tmp(folder)  # leftovers of a killed run; frame folders are swept per video
    work = [s for s in STAGES if s in stages and (s != "scenes" or cfg.kind == "cribstv")]
    if work:
        ex = make_executor(cfg.executor, cfg.jobs, cfg.ray, cfg.download.limits, cfg.worker_retries)
        try:
            for stage in work:
                STAGES[stage](rows, cfg, ex)
        finally:
            ex.close()
    return index_stage(rows, cfg)
