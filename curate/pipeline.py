"""The curate stages over a manifest: download -> [shots] -> frames -> [intrinsics] -> index, per-video workers.

Each worker takes one task and returns a `StageResult`; failures are values, never exceptions that stop
the run. Every stage reads only what earlier stages committed to disk (`curate.state`), so any stage can be
rerun alone and a killed run resumes where it stopped. The run always ends by rebuilding the index
(`curate.assemble`). Stage names (`STAGES`) are the same in the CLI, the executor labels and
``--ray-resources``.

`run` holds the dataset's lock (`curate.util.run_lock`) from start to end, so two runs never work on one
dataset at once, and refuses (`OptionsChanged`) to replace frames extracted with other options unless
the config says ``force``: nothing curated is deleted unasked.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict
from pathlib import Path

import pyarrow as pa
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from kbr.curate.assemble import assemble
from kbr.curate.assemble import write as write_index
from kbr.curate.config import CurateConfig
from kbr.curate.curated import curated_options
from kbr.curate.download.cookies import sweep_cookie_copies
from kbr.curate.download.fetch import DownloadTask, fetch_video, invalidate
from kbr.curate.download.limiter import LimiterGone, Limits
from kbr.curate.executor import STAGES, Executor, ExecutorError, LocalExecutor, RayOptions, StageResult, T, console
from kbr.curate.frames import DONE, FAILED, FrameTask, extract_video, params_options, recover_swaps, verify
from kbr.curate.index import index_dir
from kbr.curate.intrinsics import colmap
from kbr.curate.intrinsics.estimate import IntrinsicsTask, estimate_video, read_frames
from kbr.curate.intrinsics.resolve import default_k
from kbr.curate.manifest import ManifestRow
from kbr.curate.ray_executor import RayExecutor
from kbr.curate.report import stats, write_report
from kbr.curate.runlog import ffmpeg_log
from kbr.curate.shots.detect import detect_video
from kbr.curate.state import plans
from kbr.curate.status import IO_ERROR, OK, RERUN
from kbr.curate.util import atomic_write_json, read_json, run_lock, sweep_tmp, usable_cpus, worker_count


def run_pool(fn: Callable[[T], StageResult], tasks: Sequence[T], ex: Executor, label: str) -> list[StageResult]:
    """Run `fn` over `tasks` on executor `ex` under a progress bar that advances as each task finishes.

    Returns the results in task order.
    """
    results: list[StageResult | None] = [None] * len(tasks)
    columns = (TextColumn(f"[bold]{label:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.description}"))
    with Progress(*columns, console=console, transient=False, disable=not tasks) as bar:
        job = bar.add_task("", total=len(tasks))
        for i, res in ex.map(fn, tasks, label):
            results[i] = res
            bar.update(job, advance=1, description=_describe(res))
    return results  # type: ignore[return-value]


def _mark(path: Path, res: StageResult, record: dict) -> None:
    """Commit an executor-made failure (`RERUN`: the worker died or raised) where the stage keeps its records.

    On a full disk nothing is marked: the row says it, and the next run redoes the video all the same.
    """
    try:
        atomic_write_json(path, {**record, "status": res["status"], "error": res["error"]})
    except OSError:
        pass


def _describe(result: StageResult) -> str:
    return f"{result['video_id']}: {result['status']}"


def download_stage(rows: list[ManifestRow], cfg: CurateConfig, ex: Executor) -> list[StageResult]:
    """Fetch every row; all workers share the executor's download limiter."""
    cfg.videos_dir.mkdir(parents=True, exist_ok=True)
    sweep_cookie_copies()  # the private cookie copies of killed runs
    limiter = ex.limiter() if any(row.url for row in rows) else None
    tasks = [DownloadTask(row, cfg.videos_dir, cfg.download, limiter) for row in rows]
    results = run_pool(fetch_video, tasks, ex, "download")
    if limiter is not None:
        try:
            atomic_write_json(cfg.data_dir / "report" / "downloads.json", download_report(limiter.stats(), cfg))
        except (OSError, LimiterGone):  # a full disk, a dead limiter: the rows say so; the next run writes it
            pass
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


def shots_stage(rows: list[ManifestRow], cfg: CurateConfig, ex: Executor) -> list[StageResult]:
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


def frames_stage(rows: list[ManifestRow], cfg: CurateConfig, ex: Executor) -> list[StageResult]:
    """Extract frames for every row that can be (downloaded, and for CribsTV with detected shots).

    A result's ``repaired`` says why a committed video failed its check and was redone (`frames.verify`).
    """
    todo = [FrameTask(p.row.video_id, cfg.videos_dir / p.rec["file"], cfg.root,
                      cfg.data_dir / "frames" / p.row.video_id, p.params, cfg.seek, cfg.min_seek_gap_s,
                      cfg.encode_threads, tuple(cfg.frame_options(p.row).items()), ex.threads("frames"))
            for p in plans(rows, cfg) if p.params is not None]
    results = _run_decoding(extract_video, todo, cfg, ex, "frames")
    for task, res in zip(todo, results):
        if res["status"] in RERUN:  # extract_video redoes it next run; the index shows why it is missing
            _mark(task.out_dir / FAILED, res, {"key": task.params.key(), "n_frames": 0})
    return results


def intrinsics_stage(rows: list[ManifestRow], cfg: CurateConfig, ex: Executor) -> list[StageResult]:
    """COLMAP intrinsics for every video whose frames are extracted with the current parameters.

    A lost worker stores nothing: the video keeps its default K and is tried again by the next run. A
    video whose frames fail their check (`curate.frames.verify`) is left for the frames stage to redo.
    """
    tasks = []
    for p in plans(rows, cfg):
        out_dir = cfg.data_dir / "frames" / p.row.video_id
        done = read_json(out_dir / DONE)
        if p.params is None or not done or done.get("key") != p.params.key() or done["status"] != OK:
            continue
        if verify(out_dir, cfg.root, done)[1] is not None:
            continue
        frames, width, height = read_frames(cfg.root, cfg.dataset, p.row.video_id)
        fallback = default_k(cfg.kind, width, height)
        tasks.append(IntrinsicsTask(p.row.video_id, cfg.root, cfg.dataset, tuple(frames), width, height,
                                    fallback[:4] if fallback[4] else None, cfg.intrinsics, cfg.keep_workspace,
                                    threads=ex.threads("intrinsics")))
    return run_pool(estimate_video, tasks, ex, "intrinsics")


def _run_decoding(fn: Callable[[T], StageResult], tasks: Sequence[T], cfg: CurateConfig, ex: Executor,
                  label: str) -> list[StageResult]:
    """A stage that decodes videos: a file found corrupt there is invalidated so the next run fetches it again."""
    results = run_pool(fn, tasks, ex, label)
    for res in results:
        if res["status"] == "corrupt":
            invalidate(cfg.videos_dir, res["video_id"], res["status"], res["error"])
    return results


STAGE_FUNCTIONS: dict[str, Callable[[list[ManifestRow], CurateConfig, Executor], list[StageResult]]] = {
    "download": download_stage, "shots": shots_stage, "frames": frames_stage, "intrinsics": intrinsics_stage}
assert tuple(STAGE_FUNCTIONS) == STAGES


class OptionsChanged(ValueError):
    """Frames on disk were extracted with other options; `lines` name each one and say how to proceed."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__(lines[0])
        self.lines = lines


# what the user types for each option-named field (`CurateConfig.frame_options`)
OPTION_FLAGS = {"kind": "--kind", "fps": "--fps", "keep": "--keep", "every": "--every",
                "trim_start_s": "--trim-start-s", "trim_end_s": "--trim-end-s", "image_format": "--image-format",
                "jpeg_quality": "--jpeg-quality", "png_compress_level": "PNG compression level",
                "shot_margin_s": "--shot-margin-s", "detector": "--detector", "threshold": "--threshold",
                "detect_width": "--detect-width", "min_shot_s": "--min-shot-s", "static_px": "--static-px",
                "zoom_ratio": "--zoom-ratio", "blur_var": "--blur-var"}


def _shown(value: str) -> str:
    if value in ("None", ""):
        return "unset"
    try:
        x = float(value)
    except ValueError:
        return value
    return str(int(x)) if x.is_integer() else value


def changed_options(rows: list[ManifestRow], cfg: CurateConfig, stages: Iterable[str] = STAGES) -> list[str]:
    """Which options differ from the ones this dataset's extracted frames were made with; [] when none do.

    Only videos with committed images that a run of `stages` would re-extract count: a new source file
    (another sha256) or a changed manual rejects file is data, not an option, and is redone as before. A
    video not ready for extraction (CribsTV shots to detect again) counts when `stages` get it ready.

    Returns:
        One line of explanation, one line per differing option (``--keep: 100 curated, 50 asked``), and
        one line on how to proceed; or [] when nothing would be replaced.
    """
    diffs: dict[str, tuple[set[str], set[str], set[str]]] = {}  # flag -> (old values, new values, videos)
    videos: list[str] = []
    redetect = False  # an affected video needs its shots detected again, which this run does not do
    for p in plans(rows, cfg):
        done = read_json(cfg.data_dir / "frames" / p.row.video_id / DONE)
        if not isinstance(done, dict) or done.get("status") != OK or not done.get("n_frames"):
            continue  # nothing curated to lose
        if p.params is not None and done.get("key") == p.params.key():
            continue  # reused as it is
        blind = p.params is None and not {"download", "shots"} & set(stages)
        if blind and p.status != "not_detected":
            continue  # this run does not extract it
        # (not_detected under a run without the shots stage: other shot options would take the video out of
        # the index until its shots are detected again, so they stop the run like any other option)
        old = done.get("options") or params_options(done.get("params") or {})
        new = cfg.frame_options(p.row)
        differ = [k for k in new if k in old and str(old[k]) != new[k]]
        if not differ:
            continue
        videos.append(p.row.video_id)
        redetect = redetect or blind
        for k in differ:
            own = k in ("trim_start_s", "trim_end_s") and getattr(p.row, k) is not None
            flag = f"the manifest's {k} column" if own else OPTION_FLAGS.get(k, k)
            olds, news, vids = diffs.setdefault(flag, (set(), set(), set()))
            olds.add(str(old[k]))
            news.add(new[k])
            vids.add(p.row.video_id)
    if not videos:
        return []
    start, end = diffs.get("--trim-start-s"), diffs.get("--trim-end-s")
    if start and end and start == end and len(start[0]) == len(start[1]) == 1:  # one --trim-s did both
        diffs["--trim-s"] = diffs.pop("--trim-start-s")
        del diffs["--trim-end-s"]
    n = len(videos)
    lines = [f"{n} video{'s' if n > 1 else ''} under {cfg.data_dir} {'were' if n > 1 else 'was'} curated with "
             f"other frame options; this run would delete and re-extract {'their' if n > 1 else 'its'} images:"]
    for flag, (olds, news, vids) in diffs.items():
        which = "" if len(vids) == n else f" ({len(vids)} of the {n} videos)"
        lines.append(f"{flag}: {', '.join(sorted(map(_shown, olds)))} curated, "
                     f"{', '.join(sorted(map(_shown, news)))} asked{which}")
    force = "`kbr curate all` (it detects the shots again) with --force" if redetect else "--force"
    lines.append(f"nothing was changed: rerun with the curated values, or with {force} to re-extract the affected "
                 "videos, or use another --root")
    return lines


def gpu_probe() -> bool:
    """Whether the intrinsics stage can use a GPU: pycolmap is installed and a CUDA build."""
    return bool(colmap.available()) and colmap.has_gpu()


def run(rows: list[ManifestRow], cfg: CurateConfig, stages: Iterable[str],
        outcome: dict | None = None) -> tuple[pa.Table, pa.Table, pa.Table | None]:
    """Run the named stages in pipeline order, then always rebuild the index (it is cheap) and the report.

    The whole run holds ``<root>/<dataset>/.lock``, up to and including the write of ``report/stats.json``;
    before any stage, frames extracted with other options stop the run unless ``cfg.force``.

    Args:
        rows: the manifest rows.
        cfg: the run's settings.
        stages: names from `STAGES`; ``shots`` runs for CribsTV only.
        outcome: when given, filled with what the tables do not say: ``repaired``, the
            ``{video_id, reason}`` of every committed video that failed its check and was redone, and
            ``stats``, the run summary (`curate.report.stats`) written to ``report/stats.json``.

    Returns:
        The ``videos``, ``frames`` and (CribsTV) ``scenes`` tables as written.

    Raises:
        ValueError: an unknown stage name.
        OptionsChanged: the frames stage would replace frames made with other options (and not ``cfg.force``).
        curate.util.LockError: another run holds the dataset (and not ``cfg.wait``), or no lock can be made.
    """
    stages = set(stages)
    unknown = stages - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}: choose from {', '.join(STAGES)}")
    work = [s for s in STAGES if s in stages and (s != "shots" or cfg.kind == "cribstv")]
    with run_lock(cfg.data_dir, wait=cfg.wait, on_wait=lambda msg: console.print(f"[yellow]{msg}", highlight=False)):
        recover_swaps(cfg.data_dir / "frames")  # swaps a killed run left half-way: finished or undone, never lost
        if not cfg.force and (had := curated_options(cfg.data_dir).get("kind")) not in (None, cfg.kind):
            raise OptionsChanged([f"--kind {cfg.kind}: {cfg.data_dir} was curated as {had}; a {cfg.kind} index would "
                                  "drop its frames. Nothing was changed: rerun without --kind, or use another --root"])
        if "frames" in work and not cfg.force and (lines := changed_options(rows, cfg, work)):
            raise OptionsChanged(lines)
        for folder in (cfg.videos_dir, index_dir(cfg.root, cfg.dataset), cfg.data_dir / "report"):
            sweep_tmp(folder)  # leftovers of dead runs (we hold the lock); frame folders are swept per video
        repaired: list[dict] = []
        disk: dict[str, str] = {}  # video_id -> error of the rows a full disk stopped this run
        if work and cfg.executor == "local" and cfg.jobs > (n := worker_count(cfg.jobs, len(rows))):
            console.print(f"--jobs {cfg.jobs}: {n} worker process{'es' if n > 1 else ''} ({len(rows)} videos, "
                          f"{usable_cpus()} CPUs here)", highlight=False)
        if work:
            ex = make_executor(cfg.executor, cfg.jobs, cfg.ray, cfg.download.limits, cfg.worker_retries, gpu_probe,
                               log=cfg.log_path, verbose=cfg.verbose)
            try:
                with ffmpeg_log(cfg.log_path, cfg.verbose):  # FFmpeg's messages: the log
                    for stage in work:
                        results = STAGE_FUNCTIONS[stage](rows, cfg, ex)
                        repaired += [{"video_id": r["video_id"], "reason": r["repaired"]} for r in results
                                     if r.get("repaired")]
                        disk.update({r["video_id"]: r["error"] for r in results if r["status"] == IO_ERROR})
            finally:
                ex.close()
        tables = assemble(rows, cfg, disk)
        summary = stats(*tables[:2], float(cfg.fps), tables[2], repaired=repaired)
        problem, written = None, False
        try:
            write_index(cfg, *tables)  # both tables or neither
            written = True
            write_report(summary, cfg.data_dir)  # still under the lock, like every other file of the dataset
        except OSError as e:  # a full disk: the previous index stays, the summary says so in one line
            why = os.strerror(e.errno) if e.errno else str(e)
            problem = (f"the index under {index_dir(cfg.root, cfg.dataset)} was not updated ({why}); "
                       "the previous one is kept: free space and rerun") if not written else (
                f"the index was updated, but {cfg.data_dir / 'report' / 'stats.json'} was not written ({why}): "
                "free space and rerun")
        summary["index_error"] = problem  # (printed by the summary, counted by the exit status)
        if outcome is not None:
            outcome.update(repaired=repaired, stats=summary, index_error=problem)
        return tables


def make_executor(kind: str, jobs: int, ray_options: RayOptions, limits: Limits, retries: int = 3,
                  gpu_probe: Callable[[], bool] | None = None, log: Path | None = None,
                  verbose: bool = False) -> Executor:
    """The executor a run asked for.

    Args:
        kind: ``local`` or ``ray``.
        jobs: local: processes (1: in this process).
        ray_options: Ray: cluster address, local size, per-stage requests.
        limits: the download budget shared by every worker.
        retries: re-runs of a task whose worker died.
        gpu_probe: Ray: says whether a stage asking for ``gpus="auto"`` can use one (the intrinsics stage
            passes "pycolmap is a CUDA build"); None: never.
        log: Ray: the log file each task puts FFmpeg's messages in (local workers inherit the run's
            descriptor 2 from `ffmpeg_log` instead).
        verbose: Ray: FFmpeg's messages on the workers' stderr, which is sent to the terminal, instead.

    Raises:
        ExecutorError: an unknown `kind`, or Ray cannot start.
    """
    if kind == "local":
        return LocalExecutor(jobs, limits, retries)
    if kind == "ray":
        return RayExecutor(ray_options, limits, retries=retries, gpu_probe=gpu_probe, log=log, verbose=verbose)
    raise ExecutorError(f"--executor {kind!r}: choose local or ray")
