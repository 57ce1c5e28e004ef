"""What every importer shares: input errors, split files, the image check (and JPEG transcode), the index writer.

An importer turns its layout into :class:`Video` and :class:`Frame` records, checking everything it can without
decoding (folders, split lines, calibrations, listed frames on disk) and raising :class:`ImportInputError` (one
line, naming the file) before anything is written. :func:`index_images` then takes the dataset's run lock, opens
every image once (``--jobs`` processes), optionally transcodes it to JPEG, and writes ``index/{frames,videos}.parquet``
and ``index/config.json`` as one build (``curate.index.write_index``: all of them or none). An unreadable image is
left out of the frames table and its video's row says so (status ``corrupt``); the run exits 1 then.

Frames' ``path`` is absolute when the image stays where the source has it (the training side joins it to the data
root, which leaves an absolute path as it is), and relative to the root when it was transcoded under
``ROOT/<dataset>/frames/``.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import pyarrow as pa

from kbr.curate.index import FRAMES, VIDEOS, index_dir, write_index
from kbr.curate.util import commit, die_with_parent, run_lock, sweep_tmp, tmp_name, worker_count

SPLIT_FILES = {"train": "train_files.txt", "val": "val_files.txt", "test": "test_files.txt"}
PRECEDENCE = ("test", "val", "train")  # a frame listed in two split files keeps the first: test is never a target
CORRUPT = "corrupt"


class ImportInputError(ValueError):
    """Bad input to an importer (a folder, split file, calibration or listed frame); the message is one line."""


def folder(path: Path, what: str) -> Path:
    """`path` when it is a folder; otherwise an :class:`ImportInputError` naming `what` (``SRC``, ``--splits``)."""
    p = Path(path)
    if not p.is_dir():
        raise ImportInputError(f"{what} {p}: {'not a folder' if p.exists() else 'no such folder'}")
    return p


def read_splits(splits: Path, n_fields: int, required: Iterable[str] = ("train",),
                splits_ok: Iterable[str] = ("train", "val", "test")) -> dict[str, list[tuple[str, int, list[str]]]]:
    """The split files of folder `splits`: ``{split: [(where, line number, fields), ...]}``.

    Args:
        splits: the ``--splits`` folder.
        n_fields: the number of space-separated fields of a line.
        required: splits whose file must be there.
        splits_ok: splits read when their file is there.

    Raises:
        ImportInputError: no such folder, a required file missing, or a line with another number of fields
            (``FILE:LINE``). Blank lines are skipped.
    """
    folder(splits, "--splits")
    out: dict[str, list[tuple[str, int, list[str]]]] = {}
    for split in splits_ok:
        path = Path(splits) / SPLIT_FILES[split]
        if not path.is_file():
            if split in required:
                raise ImportInputError(f"--splits {splits}: no {SPLIT_FILES[split]}")
            continue
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ImportInputError(f"{path}: cannot read ({e})") from None
        rows = []
        for i, line in enumerate(text.splitlines(), 1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != n_fields:
                raise ImportInputError(f"{path}:{i}: {n_fields} fields expected, got {len(fields)}: {line.strip()!r}")
            rows.append((str(path), i, fields))
        if not rows and split in required:  # an empty list would replace an index with an empty one
            raise ImportInputError(f"{path}: no split line (the file is empty): nothing to import")
        out[split] = rows
    return out


def frame_number(text: str, where: str) -> int:
    """A frame number of a split line (``0000000005``, ``5``, ``00042``); :class:`ImportInputError` naming `where`."""
    if not text.isdigit():
        raise ImportInputError(f"{where}: frame {text!r} is not a number")
    return int(text)


@dataclass(frozen=True)
class Video:
    """One camera sequence: a KITTI drive and camera, a Mannequin Challenge clip."""

    video_id: str
    seq: str
    path: Path  # the folder its images are in
    category: str
    subcategory: str
    fps: float | None
    vcodec: str  # the images' format: png, jpeg


@dataclass(frozen=True)
class Frame:
    """One image of a video, its split and its intrinsics (pixels, at the size ``K_hw`` they were calibrated at)."""

    video_id: str
    frame: int
    src: Path
    split: str  # train, val, test (never a target nor a support) or gap (a support only)
    K: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy
    K_hw: tuple[int, int] | None = None  # (height, width) K refers to; None: the stored size
    time_s: float | None = None


def assign(listed: dict[tuple, tuple[str, str]], key: tuple, split: str, where: str) -> None:
    """Record that split-file line `where` lists frame `key` in `split` (a second listing keeps :data:`PRECEDENCE`)."""
    old = listed.get(key)
    if old is None or PRECEDENCE.index(split) < PRECEDENCE.index(old[0]):
        listed[key] = (split, where)


def check_run(n_frames: int, where: Path) -> None:
    """A video needs at least two frames (a target needs a neighbour on each side; one frame is bad input)."""
    if n_frames < 2:
        raise ImportInputError(f"{where}: {n_frames} frame{'s' if n_frames != 1 else ''}: a video needs at least 2 "
                               "(targets need neighbours as supports)")


def probe(task: tuple[str, str | None, int]) -> tuple[int, int, int, str | None]:
    """Open one image: ``(width, height, bytes, error)``; with an output path, decode it fully and save it as JPEG.

    Without a transcode, a PNG's chunks are checked (CRCs, the end) and a JPEG is decoded at 1/8 scale (the whole
    entropy-coded stream is read), so a truncated or damaged file is found without a full decode.
    """
    from PIL import Image

    src, out, quality = task
    try:
        size = os.path.getsize(src)
        with Image.open(src) as im:
            w, h = im.size
            if out is not None:
                if not _good_copy(out, w, h):  # a copy cut or damaged since: made again
                    rgb = im.convert("RGB")
                    tmp = tmp_name(Path(out))
                    rgb.save(tmp, "JPEG", quality=quality)
                    commit(tmp, Path(out))
            elif im.format == "PNG":
                im.verify()
            else:
                im.draft("RGB", (max(1, w // 8), max(1, h // 8)))
                im.load()
    except (OSError, ValueError, SyntaxError) as e:  # PIL raises SyntaxError for some broken PNG chunks
        return 0, 0, 0, f"{type(e).__name__}: {e}"
    return w, h, size, None


def _good_copy(path: str, w: int, h: int) -> bool:
    """Whether the JPEG copy at `path` is there and decodes in full at `w` x `h`."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
            return im.format == "JPEG" and im.size == (w, h)
    except (OSError, ValueError, SyntaxError):
        return False


def check_target(data_dir: Path, kind: str) -> None:
    """Refuse (:class:`ImportInputError`) a dataset folder that holds something an import of `kind` would replace.

    A curated SlowTV or CribsTV dataset (its ``index/config.json``, frame markers or download records) or an import
    of another kind is never overwritten: the message names ``--dataset``.
    """
    from kbr.curate.index import read_config

    config = read_config(data_dir.parent, data_dir.name) or {}
    had = config.get("kind") if config else None
    if had is None and (any(data_dir.glob("frames/*/_done.json")) or any(data_dir.glob("videos/*.json"))):
        had = "curated"
    if had is not None and had != kind:
        what = f"a curated {had} dataset" if had != "curated" else "a curated dataset (frames/, videos/)"
        if had in ("kitti", "mannequin"):
            what = f"a {had} import"
        raise ImportInputError(f"--dataset {data_dir.name}: {data_dir} holds {what}; importing {kind} there would "
                               "replace its index: choose another --dataset")


def _probe_all(tasks: list[tuple[str, str | None, int]], jobs: int) -> list[tuple[int, int, int, str | None]]:
    from concurrent.futures.process import BrokenProcessPool

    jobs = worker_count(jobs, len(tasks))  # never more processes than images or CPUs
    if jobs <= 1:
        return [probe(t) for t in tasks]
    out: list[tuple[int, int, int, str | None]] = []
    try:
        with ProcessPoolExecutor(jobs, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            for res in pool.map(probe, tasks, chunksize=max(1, min(256, len(tasks) // (8 * jobs)))):
                out.append(res)
    except BrokenProcessPool:  # a worker was killed (out of memory, by hand): the rest is checked here
        out += [probe(t) for t in tasks[len(out):]]
    return out


def _k_at(f: Frame, w: int, h: int) -> tuple[float | None, ...]:
    if f.K is None:
        return None, None, None, None
    fx, fy, cx, cy = f.K
    kh, kw = f.K_hw or (h, w)
    sx, sy = w / kw, h / kh
    return fx * sx, fy * sy, cx * sx, cy * sy


def _video_row(v: Video, rows: list[dict], bad: list[tuple[Path, str]], n_bytes: int) -> dict:
    sizes = Counter((r["width"], r["height"]) for r in rows)
    (w, h), _ = sizes.most_common(1)[0] if sizes else ((None, None), 0)
    k = next(((r["fx"], r["fy"], r["cx"], r["cy"]) for r in rows if r["fx"] is not None), (None,) * 4)
    error = None
    if bad:
        error = f"{len(bad)} unreadable image{'s' if len(bad) > 1 else ''} left out, first {bad[0][0]}: {bad[0][1]}"
    return {"video_id": v.video_id, "seq": v.seq, "url": None, "path": str(v.path), "category": v.category,
            "subcategory": v.subcategory, "status": CORRUPT if bad else "ok", "error": error, "attempts": 0,
            "duration_s": None, "fps": v.fps, "width": w, "height": h, "vcodec": v.vcodec, "format_id": None,
            "bytes": n_bytes, "sha256": None, "downloader_version": None, "trim_start_s": None, "trim_end_s": None,
            "n_frames": len(rows), "fx": k[0], "fy": k[1], "cx": k[2], "cy": k[3], "k1": None, "k2": None,
            "p1": None, "p2": None, "camera_model": "PINHOLE" if k[0] is not None else None,
            "k_source": "calibration" if k[0] is not None else None, "k_status": "ok" if k[0] is not None else None,
            "k_error": None, "k_registered": None, "ts_repaired": None}


def index_images(root: Path, dataset: str, videos: list[Video], frames: list[Frame], settings: dict, *,
                jobs: int = 1, transcode: str | None = None, jpeg_quality: int = 95, wait: bool = False) -> dict:
    """Check every image and write ``ROOT/<dataset>/index/{frames,videos}.parquet`` + ``config.json``.

    Args:
        root: the data root.
        dataset: the dataset's folder name under `root`.
        videos: the videos (every one has frames in `frames`).
        frames: every frame of every video, with its split and intrinsics.
        settings: what the importer was given (stored in ``index/config.json``).
        jobs: processes that open the images.
        transcode: ``jpg``: decode each image once and keep a JPEG copy under ``ROOT/<dataset>/frames/``, which
            the index then points at; None: the index points at the source images.
        jpeg_quality: the transcode's JPEG quality.
        wait: wait for another run holding the dataset instead of failing.

    Returns:
        A summary: ``videos``, ``corrupt`` (videos with unreadable images), ``frames`` (indexed), ``bad`` (images
        left out), ``splits`` (frames per split) and ``index`` (the folder).

    Raises:
        curate.util.LockError: another run holds the dataset, or the root is not writable.
    """
    data_dir = Path(root) / dataset
    out_dir = data_dir / "frames"
    with run_lock(data_dir, wait=wait):
        check_target(data_dir, settings.get("kind", ""))
        sweep_tmp(out_dir)
        outs: list[str | None] = [None] * len(frames)
        if transcode:
            for i, f in enumerate(frames):
                outs[i] = str(out_dir / f.video_id / f"{f.frame:010d}.jpg")
            for vid in {f.video_id for f in frames}:
                (out_dir / vid).mkdir(parents=True, exist_ok=True)
        results = _probe_all([(str(f.src), o, jpeg_quality) for f, o in zip(frames, outs)], jobs)
        by_video: dict[str, list[dict]] = {v.video_id: [] for v in videos}
        bad: dict[str, list[tuple[Path, str]]] = {v.video_id: [] for v in videos}
        n_bytes: Counter = Counter()
        meta = {v.video_id: v for v in videos}
        for f, o, (w, h, size, err) in zip(frames, outs, results):
            if err is not None:
                bad[f.video_id].append((f.src, err))
                continue
            n_bytes[f.video_id] += size
            v = meta[f.video_id]
            fx, fy, cx, cy = _k_at(f, w, h)
            path = Path(o).relative_to(root).as_posix() if o else str(Path(f.src).resolve())
            by_video[f.video_id].append({
                "dataset": dataset, "video_id": f.video_id, "category": v.category, "subcategory": v.subcategory,
                "segment": 0, "frame": f.frame, "time_s": f.time_s, "path": path, "width": w, "height": h,
                "split": f.split, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "k1": None, "k2": None, "p1": None,
                "p2": None})
        vrows = [_video_row(v, by_video[v.video_id], bad[v.video_id], n_bytes[v.video_id]) for v in videos]
        frows = [r for v in videos for r in sorted(by_video[v.video_id], key=lambda r: r["frame"])]
        idx = index_dir(root, dataset)
        config = {**settings, "dataset": dataset, "transcode": transcode,
                  "jpeg_quality": jpeg_quality if transcode else None,
                  "imported": datetime.now().astimezone().isoformat(sep=" ", timespec="seconds")}
        write_index(idx, {"frames": pa.Table.from_pylist(frows, schema=FRAMES),
                          "videos": pa.Table.from_pylist(vrows, schema=VIDEOS)}, config=config)
    splits = Counter(r["split"] for r in frows)
    return {"videos": len(vrows), "corrupt": sum(1 for r in vrows if r["status"] != "ok"), "frames": len(frows),
            "bad": sum(len(b) for b in bad.values()), "splits": dict(splits), "index": idx,
            "first_bad": next((f"{p}: {e}" for b in bad.values() for p, e in b), None)}
