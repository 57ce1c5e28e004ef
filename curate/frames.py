"""Frame stage: decode one video, keep the 100-of-250 ticks of its 10-FPS grid, write only those images.

One call handles one video and returns a status value instead of raising (``ok``, ``too_short``,
``corrupt``). Its outputs under ``frames/<video_id>/`` are

- ``<segment:04d>/<frame:07d>.jpg`` (or ``.png``): the kept images, each written by temporary name and
  rename;
- ``_frames.parquet``: one row per kept image (`FRAME_PART` schema), also written atomically;
- ``_done.json``: written last, the commit marker holding the parameters the images were made with.

A run killed at any point leaves no marker for the video it was working on, and the next run redoes
that video from scratch. A video whose marker matches the current parameters is skipped only after
`verify`: its part file reads and every image it lists exists with non-zero size; otherwise that video
alone is redone and the result says why (``repaired``). The marker also keeps the run's options by name
(`params_options`), so a run with other options can say which ones differ before anything is deleted.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from kbr.curate.index import FRAME_PART
from kbr.curate.sampling import exact, grid_window, kept_blocks, shot_blocks
from kbr.curate.status import OK, RERUN, StageResult
from kbr.curate.util import TMP_MARK, atomic_write_json, commit, fsync_dir, read_json, tmp_name, usable_cpus
from kbr.curate.video import VideoError, duration, sample_displayed, upright, upright_size

DONE = "_done.json"
PART = "_frames.parquet"
FAILED = "_failed.json"  # the last extraction failed (damaged source): the committed frames beside it are kept
DAMAGED = "_damaged.json"  # images that do not decode (`kbr curate verify`): the video is redone by the next run


@dataclass(frozen=True)
class FrameParams:
    """Everything that changes which images are written; a change re-extracts the video.

    ``kind="slowtv"`` keeps `keep` of every `every` grid frames after the trims; ``kind="cribstv"`` keeps
    every grid frame inside each of `shots` (``(scene, start_s, end_s)``, the kept shots), no trim.
    """

    kind: str = "slowtv"
    fps: str = "10"
    keep: int = 100
    every: int = 250
    trim_start_s: str = "300"
    trim_end_s: str = "300"
    image_format: str = "jpg"
    jpeg_quality: int = 95
    png_compress_level: int = 3
    shots: tuple[tuple[int, float, float], ...] = ()
    shot_margin_s: float = 0.1
    source_sha256: str = ""

    def key(self) -> str:
        """Short hex fingerprint of every field."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


# FrameParams fields a user sets by option, per kind (shots and source_sha256 follow from the data, not options)
OPTION_FIELDS = {
    "slowtv": ("kind", "fps", "keep", "every", "trim_start_s", "trim_end_s", "image_format", "jpeg_quality",
               "png_compress_level"),
    "cribstv": ("kind", "fps", "image_format", "jpeg_quality", "png_compress_level", "shot_margin_s"),
}


def params_options(params: dict) -> dict[str, str]:
    """The option-set fields of a `FrameParams` (as `asdict` gives it, or as a marker stores it), as text."""
    fields = OPTION_FIELDS.get(params.get("kind", "slowtv"), OPTION_FIELDS["slowtv"])
    return {k: str(params[k]) for k in fields if k in params}


@dataclass(frozen=True)
class FrameTask:
    """One video's frame job. `out_dir` is ``<root>/<dataset>/frames/<video_id>``."""

    video_id: str
    source: Path
    root: Path
    out_dir: Path
    params: FrameParams
    seek: bool = True
    min_seek_gap_s: float = 5.0
    encode_threads: int = 2
    options: tuple[tuple[str, str], ...] = ()  # the run's options by name, kept in the marker (`params_options`)
    threads: int = 0  # native threads the task may use (`Executor.threads`); 0: the usable CPUs


def frame_threads(task: FrameTask) -> bool:
    """Whether FFmpeg should decode `task`'s video with frame threads as well as slice threads.

    Only when the task has more cores than the decoding thread and the JPEG threads beside it already use:
    on 2 cores frame threads made a 60-s 720p clip's extraction 1.96 s against 1.70 s with slice threads
    alone (same images; bench/extract.py), and with ``--jobs`` processes per core they oversubscribe.
    """
    return (task.threads or usable_cpus()) > 1 + max(1, task.encode_threads)


def verify(out_dir: Path, root: Path, done: dict | None = None) -> tuple[pa.Table | None, str | None]:
    """Check one video's committed frames: the part file reads and every image it lists is there, non-empty.

    One ``stat`` per image, nothing is decoded.

    Args:
        out_dir: ``<root>/<dataset>/frames/<video_id>``.
        root: the data root (the part file's paths are relative to it).
        done: the video's marker; its ``n_frames`` must match the part file's rows.

    Returns:
        ``(part table, None)`` when everything checks, else ``(None, what is wrong)`` in one line.
    """
    try:
        with pq.ParquetFile(out_dir / PART) as f:  # (one file: read_table's dataset layer costs a run ~0.1 s)
            part = f.read()
    except FileNotFoundError:
        return None, f"{PART} is missing"
    except (OSError, pa.ArrowException) as e:
        why = (str(e).strip().splitlines() or [""])[0].replace(str(out_dir / PART), PART)[:200]
        return None, f"{PART} is unreadable ({type(e).__name__}: {why})"
    if missing := [n for n in FRAME_PART.names if n not in part.column_names]:
        return None, f"{PART} lacks the columns {', '.join(missing)}"
    if done is not None and part.num_rows != done.get("n_frames"):
        return None, f"{PART} lists {part.num_rows} images, {DONE} says {done.get('n_frames')}"
    vid = out_dir.name  # a folder moved or swapped with another video's: its part file and paths name that one
    if (other := next((v for v in part.column("video_id").to_pylist() if v != vid), None)) is not None:
        return None, f"{PART} is the part file of {other!r}, not of {vid!r} (frame folders moved or swapped?)"
    prefix = f"{Path(out_dir).relative_to(root).as_posix()}/" if Path(out_dir).is_relative_to(root) else ""
    if (stray := next((r for r in part.column("path").to_pylist() if not (r or "").startswith(prefix)), None)):
        return None, f"{PART} lists {stray}, outside frames/{vid}/ (frame folders moved or swapped?)"
    damaged = read_json(out_dir / DAMAGED)
    if isinstance(damaged, dict) and damaged.get("images"):
        bad = damaged["images"]
        return None, f"{len(bad)} of {part.num_rows} images do not decode (first: {bad[0]}; `kbr curate verify`)"
    bad = []
    for rel in part.column("path").to_pylist():
        try:
            if os.stat(Path(root) / rel).st_size > 0:
                continue
        except (OSError, TypeError):
            pass
        bad.append(rel)
    if bad:
        return None, f"{len(bad)} of {part.num_rows} images missing or empty (first: {bad[0]})"
    return part, None


def _encode(frame, path: Path, params: FrameParams) -> None:
    """RGB-convert, turn upright (display rotation) and encode one frame (in a worker thread, beside the decoder)."""
    img = upright(frame, padded=params.image_format != "png")  # (JPEG writes RGBX as RGB: no copy needed)
    tmp = tmp_name(path)
    if params.image_format == "png":
        img.save(tmp, format="PNG", compress_level=params.png_compress_level)
    else:
        img.save(tmp, format="JPEG", quality=params.jpeg_quality)
    tmp.replace(path)


def _write_images(task: FrameTask, dest: Path, info: dict | None = None) -> list[dict]:
    """Write the kept images under `dest` (the staging folder); the rows name them where they will be."""
    p = task.params
    fps = exact(p.fps)
    if p.kind == "cribstv":
        blocks = shot_blocks(list(p.shots), fps, p.shot_margin_s)
    else:
        window = grid_window(duration(task.source), exact(p.trim_start_s), exact(p.trim_end_s), fps)
        blocks = kept_blocks(window, fps, p.keep, p.every)
    rows: list[dict] = []
    in_flight: deque[Future] = deque()
    made_dirs: set[int] = set()
    with ThreadPoolExecutor(max_workers=max(1, task.encode_threads)) as pool:
        try:
            for tick, t_src, frame in sample_displayed(task.source, blocks, seek=task.seek,
                                                      min_seek_gap_s=task.min_seek_gap_s, info=info,
                                                      threads=frame_threads(task)):
                seg_dir = dest / f"{tick.segment:04d}"
                if tick.segment not in made_dirs:
                    seg_dir.mkdir(parents=True, exist_ok=True)
                    made_dirs.add(tick.segment)
                path = seg_dir / f"{tick.frame:07d}.{p.image_format}"
                in_flight.append(pool.submit(_encode, frame, path, p))
                while len(in_flight) > 4 * max(1, task.encode_threads):
                    in_flight.popleft().result()
                width, height = upright_size(frame)  # as stored: turned the way a player shows it
                final = task.out_dir / seg_dir.name / path.name
                rows.append({"video_id": task.video_id, "segment": tick.segment, "frame": tick.frame,
                             "time_s": float(t_src), "path": final.relative_to(task.root).as_posix(),
                             "width": width, "height": height})
        finally:
            for fut in in_flight:
                fut.result()
    return rows


def staging(out_dir: Path) -> Path:
    """Where a video's frames are extracted before they replace ``out_dir`` (``frames/.tmp-<video_id>``)."""
    return out_dir.with_name(f"{TMP_MARK}{out_dir.name}")


def _old(out_dir: Path) -> Path:
    """Where `_swap` parks a video's committed frames while the new ones move in (``frames/.tmp-old-<id>``)."""
    return out_dir.with_name(f"{TMP_MARK}old-{out_dir.name}")


def _complete(folder: Path) -> dict | None:
    """The marker of a committed extraction in `folder` (its part file lists ``n_frames`` images), else None."""
    done = read_json(folder / DONE)
    if not isinstance(done, dict) or "status" not in done:
        return None
    if done["status"] == OK:
        try:
            if pq.read_metadata(folder / PART).num_rows != done.get("n_frames"):
                return None
        except (OSError, pa.ArrowException):
            return None
    return done


def _recover(out_dir: Path) -> bool:
    """Finish or undo one video's swap a killed run left; True when its folder was put back."""
    old, stage = _old(out_dir), staging(out_dir)
    put = False
    if not out_dir.exists() and (old.exists() or stage.is_dir()):
        new, prev = _complete(stage), _complete(old) if old.exists() else None
        if new is not None and (new["status"] == OK or prev is None or prev["status"] != OK):
            os.replace(stage, out_dir)
            put = True
        elif old.exists():
            os.replace(old, out_dir)
            put = True
        if put:
            fsync_dir(out_dir.parent)
    if out_dir.exists():
        shutil.rmtree(old, ignore_errors=True)  # only once the video has its folder again
    return put


def recover_swaps(frames_dir: Path) -> list[str]:
    """Finish or undo the swaps (`_swap`) a killed run left under `frames_dir`, from what is on disk alone.

    Killed after ``<id>`` became ``.tmp-old-<id>`` and before the staged ``.tmp-<id>`` came in, the video has no
    folder: the staged copy is renamed in when it is complete (its marker and part file are there, and it is ``ok``
    or the old one is not), else the old one is renamed back. The old copy is deleted only once ``<id>`` is there.
    Call it with the dataset's run lock held, before anything reads the frames.

    Returns:
        The ids whose folder was put back.
    """
    frames_dir = Path(frames_dir)
    if not frames_dir.is_dir():
        return []
    ids = set()
    for p in frames_dir.glob(f"{TMP_MARK}*"):
        if p.is_dir():
            name = p.name[len(TMP_MARK):]  # .tmp-<id> (staged) or .tmp-old-<id> (parked)
            ids.add(name.removeprefix("old-"))
    return [vid for vid in sorted(ids) if _recover(frames_dir / vid)]


def _swap(stage: Path, out_dir: Path) -> None:
    """Put the complete extraction `stage` in place of `out_dir` (two renames; the old folder goes after)."""
    trash = _old(out_dir)
    if out_dir.exists():
        shutil.rmtree(trash, ignore_errors=True)  # (a swap that ended; `recover_swaps` ran at start-up)
        os.replace(out_dir, trash)
    os.replace(stage, out_dir)
    fsync_dir(out_dir.parent)
    shutil.rmtree(trash, ignore_errors=True)


def _commit(stage: Path, task: FrameTask, rows: list[dict], marker: dict) -> None:
    """Write the part file and then the marker into `stage`, and swap it in."""
    tmp = tmp_name(stage / PART)
    pq.write_table(pa.Table.from_pylist(rows, schema=FRAME_PART), tmp)
    commit(tmp, stage / PART)
    atomic_write_json(stage / DONE, marker)
    _swap(stage, task.out_dir)


def _kept_earlier(done: dict | None) -> int:
    """How many committed images a failed extraction must leave in place (0: none)."""
    return int(done.get("n_frames") or 0) if done and done.get("status") == OK else 0


def extract_video(task: FrameTask) -> StageResult:
    """Run the frame stage for one video. Returns ``{video_id, status, error, n_frames, cached, repaired}``.

    ``repaired`` is None, or why the committed frames could not be reused (`verify`) and were redone.
    A fresh extraction also returns (and keeps in the marker) ``ts_repaired``: whether the decoder's
    timestamps were out of order and repaired (`curate.video`; None unless ``ok``).
    The caller decides whether other parameters may replace committed frames (`curate.pipeline` asks the
    user first); here a marker with another key is simply redone.

    Frames are extracted into `staging` and swapped in only when the extraction ended: a result other than ``ok``
    (a damaged source, one too short or without kept shots now, a full disk) never replaces committed frames;
    they stay as they were, and the failure is kept beside them in ``_failed.json`` (`FAILED`) for the index.
    """
    result = {"video_id": task.video_id, "status": "ok", "error": None, "n_frames": 0, "cached": False,
              "repaired": None}
    key = task.params.key()
    stage = staging(task.out_dir)
    staged = read_json(stage / DONE)
    if isinstance(staged, dict) and staged.get("key") == key:  # complete, killed before the swap
        _swap(stage, task.out_dir)
    done = read_json(task.out_dir / DONE)
    done = done if isinstance(done, dict) and "status" in done else None
    if done and done.get("key") == key and done["status"] not in RERUN:
        cached = {**result, **{k: done.get(k) for k in ("status", "error", "n_frames")}, "cached": True}
        if done["status"] != OK:
            return cached
        _, problem = verify(task.out_dir, task.root, done)
        if problem is None:
            return cached
        result["repaired"] = problem
    elif done is None and (task.out_dir / PART).exists():
        result["repaired"] = f"{DONE} is missing or unreadable"
    shutil.rmtree(stage, ignore_errors=True)  # what a killed run left
    info: dict = {}  # ts_repaired: whether the decoder's timestamps needed repair (curate.video)
    try:
        stage.mkdir(parents=True)
        rows = _write_images(task, stage, info)
        if not rows and task.params.kind == "cribstv":
            result.update(status="no_shots", error="no shot passed the filters")
        elif not rows:
            result.update(status="too_short", error="no frame left after trimming "
                          f"{task.params.trim_start_s} s + {task.params.trim_end_s} s"
                          + ("; try --trim-s 0"  # a short clip under SlowTV's 300 s trims
                             if float(task.params.trim_start_s) + float(task.params.trim_end_s) > 0 else ""))
    except VideoError as e:
        result.update(status="corrupt", error=str(e))
        rows = []
    except OSError as e:  # disk full, permissions: not the video's fault, so not cached
        shutil.rmtree(stage, ignore_errors=True)
        return {**result, "status": "io_error", "error": f"{type(e).__name__}: {e}"}
    if result["status"] != OK and (n := _kept_earlier(done)):  # never swapped in over a complete extraction
        shutil.rmtree(stage, ignore_errors=True)
        why = "the source is damaged" if result["status"] == "corrupt" else "the source gives none now"
        result["error"] += (f" ({why}; the {n} frames extracted earlier are kept in "
                            f"frames/{task.video_id} until it is restored or replaced)")
        try:
            atomic_write_json(task.out_dir / FAILED, {"key": key, **result})
        except OSError:
            pass  # the result row says it all the same
        return result
    if result["status"] != OK:
        rows = []
    result["n_frames"] = len(rows)
    result["ts_repaired"] = info.get("ts_repaired") if result["status"] == OK else None
    options = dict(task.options) or params_options(asdict(task.params))
    try:
        _commit(stage, task, rows, {"key": key, "params": asdict(task.params), "options": options, **result})
    except OSError as e:
        shutil.rmtree(stage, ignore_errors=True)
        return {**result, "status": "io_error", "error": f"{type(e).__name__}: {e}", "n_frames": 0}
    return result
