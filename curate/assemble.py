"""Index assembly: every row's committed records gathered into ``index/{videos,frames}.parquet`` (+ ``scenes``).

Reads only what the stages committed (download records, ``_done.json`` markers, frame part files, shot
records, intrinsics results) and writes each table by temporary name and rename. Cheap, so every run ends with it.
A video is ``ok`` in the index only when its frames pass `curate.frames.verify` (the part file reads, every
image is there): a damaged one is ``not_extracted`` with the reason, and the next frames run redoes it.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from kbr.curate.config import CurateConfig
from kbr.curate.frames import DONE, FAILED, verify
from kbr.curate.index import FRAMES, SCENES, VIDEOS, index_dir, write_index
from kbr.curate.intrinsics.camera import DISTORTION
from kbr.curate.intrinsics.resolve import camera
from kbr.curate.manifest import ManifestRow
from kbr.curate.sampling import assign_shot_splits, assign_splits
from kbr.curate.state import Plan, plans
from kbr.curate.status import IO_ERROR, OK
from kbr.curate.util import read_json, redact_url


def _video_row(p: Plan, done: dict | None, cfg: CurateConfig) -> dict:
    row, rec = p.row, p.rec
    status, error = p.status, p.error
    if status == OK:
        failed = read_json(cfg.data_dir / "frames" / row.video_id / FAILED)  # the last try, when it kept nothing
        if done and done.get("key") == p.params.key():
            status, error = done["status"], done["error"]
        elif isinstance(failed, dict) and failed.get("key") == p.params.key():
            status, error = failed["status"], failed["error"]
        elif not done:
            status, error = "not_extracted", "download ok, frames not extracted yet"
        else:
            status, error = "stale", "frames were made with other parameters: run `kbr curate frames`"
    params = p.params or cfg.frame_params(row, "")
    cam = camera(cfg.root, cfg.dataset, cfg.kind, row.video_id, rec.get("width"), rec.get("height"))
    return {
        "video_id": row.video_id, "seq": row.seq, "url": row.url and redact_url(row.url),
        "path": str(row.path) if row.path else None,
        "category": row.category, "subcategory": row.subcategory, "status": status, "error": error,
        "attempts": rec.get("attempts", 0), "duration_s": rec.get("duration_s"), "fps": rec.get("fps"),
        "width": rec.get("width"), "height": rec.get("height"), "vcodec": rec.get("vcodec"),
        "format_id": rec.get("format_id"), "bytes": rec.get("bytes"), "sha256": rec.get("sha256"),
        "downloader_version": rec.get("downloader_version"), "trim_start_s": float(params.trim_start_s),
        "trim_end_s": float(params.trim_end_s), "n_frames": done["n_frames"] if status == OK else 0, **cam,
        "ts_repaired": done.get("ts_repaired") if status == OK else None,
    }


def _shot_splits(p: Plan, cfg: CurateConfig) -> dict[int, str]:
    kept = [s["scene"] for s in p.shots if s["keep"]]
    return dict(zip(kept, assign_shot_splits(len(kept), cfg.shot_train_frac)))


def _frame_rows(part: pa.Table, p: Plan, vrow: dict, cfg: CurateConfig) -> pa.Table:
    frames = part.column("frame").to_pylist()
    if any(a > b for a, b in zip(frames, frames[1:])):  # (written in order: sorting, casting import pyarrow.compute)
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
    return pa.table({f.name: cols[f.name] if cols[f.name].type == f.type else cols[f.name].cast(f.type)
                     for f in FRAMES}, schema=FRAMES)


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
             "sharpness": float(np.median(s["sharpness"])) if s["sharpness"] else None,
             "hint": s.get("hint")} for s in p.shots]


def build_index(rows: list[ManifestRow], cfg: CurateConfig) -> tuple[pa.Table, pa.Table, pa.Table | None]:
    """Gather every row's committed records into ``index/{videos,frames}.parquet`` (+ ``scenes`` for CribsTV)."""
    tables = assemble(rows, cfg)
    write(cfg, *tables)
    return tables


def assemble(rows: list[ManifestRow], cfg: CurateConfig,
             disk: dict[str, str] | None = None) -> tuple[pa.Table, pa.Table, pa.Table | None]:
    """The ``videos``, ``frames`` and (CribsTV) ``scenes`` tables of every row's committed records (not written).

    `disk`: ``{video_id: error}`` of the rows this run could not write (a full disk: nothing was committed for
    them), shown as ``io_error`` without frames.
    """
    disk = disk or {}
    vrows, parts, scenes = [], [], []
    for p in plans(rows, cfg, warn=True):
        frames_dir = cfg.data_dir / "frames" / p.row.video_id
        done = read_json(frames_dir / DONE)
        vrow = _video_row(p, done, cfg)
        if p.row.video_id in disk:
            vrow.update(status=IO_ERROR, error=disk[p.row.video_id], n_frames=0, ts_repaired=None)
        vrows.append(vrow)
        part = None
        if vrow["status"] == OK:
            part, problem = verify(frames_dir, cfg.root, done)
            if problem is None:
                parts.append(_frame_rows(part, p, vrow, cfg))
            else:
                vrow.update(status="not_extracted", n_frames=0, error=f"frames/{p.row.video_id}: {problem}: run "
                            "`kbr curate frames` to redo this video")
        if p.shots:
            from kbr.curate.shots.contact import write_html, write_png  # (CribsTV only: PIL's drawing and more)

            scenes += _scene_rows(p, part, cfg)
            try:
                write_html(p.row.video_id, p.shots, cfg.contact_dir)
                write_png(p.row.video_id, p.shots, cfg.contact_dir)
            except OSError:  # a full disk: the sheets are for review and come back with the next run
                pass
    videos = pa.Table.from_pylist(vrows, schema=VIDEOS)
    frames = pa.concat_tables(parts) if parts else FRAMES.empty_table()
    scene_table = pa.Table.from_pylist(scenes, schema=SCENES) if cfg.kind == "cribstv" else None
    return videos, frames, scene_table


def write(cfg: CurateConfig, videos: pa.Table, frames: pa.Table, scenes: pa.Table | None) -> None:
    """Write the index tables and ``config.json`` of one build as a pair (`curate.index.write_index`).

    Raises:
        OSError: a full disk or another write error; the previous index is then left as it was.
    """
    tables = {"videos": videos, "frames": frames, **({"scenes": scenes} if scenes is not None else {})}
    write_index(index_dir(cfg.root, cfg.dataset), tables, config=cfg.to_dict())
