"""End-of-run summary: a rich table on the terminal and the same numbers in ``report/stats.json``."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pyarrow as pa
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from kbr.curate.index import SPLITS
from kbr.curate.util import atomic_write_json

MAX_LISTED = 10  # failed rows and split warnings listed one per line in the summary; the rest are counted


def failures(videos: pa.Table) -> list[dict]:
    """``{video_id, status, error}`` of every row that is not ``ok``, the error cut to its first line."""
    out = []
    for r in videos.select(["video_id", "status", "error"]).to_pylist():
        if r["status"] != "ok":
            first = (r["error"] or "").strip().splitlines()
            out.append({**r, "error": first[0][:300] if first else None})
    return out


def split_counts(videos: pa.Table, frames: pa.Table) -> dict[str, dict[str, int]]:
    """Frames per split of every ``ok`` video (zeros for a video with no frames)."""
    out = {v: dict.fromkeys(SPLITS, 0) for v, s in zip(videos.column("video_id").to_pylist(),
                                                       videos.column("status").to_pylist()) if s == "ok"}
    for v, split in zip(frames.column("video_id").to_pylist(), frames.column("split").to_pylist()):
        if v in out:
            out[v][split] += 1
    return out


def stats(videos: pa.Table, frames: pa.Table, fps: float, scenes: pa.Table | None = None,
          repaired: list[dict] | None = None) -> dict:
    """Counts by status class, frames by category and split, hours of source video and of kept frames.

    For CribsTV also the shots kept and rejected by reason. `repaired`: the ``{video_id, reason}`` of the
    videos this run redid because their committed frames failed the reuse check (``curate.pipeline.run``'s
    outcome); counted under ``repaired`` and listed under ``repairs``.
    """
    status = Counter(videos.column("status").to_pylist())
    per_cat: dict[str, dict[str, int]] = {}
    for cat, split in zip(frames.column("category").to_pylist(), frames.column("split").to_pylist()):
        per_cat.setdefault(cat, dict.fromkeys(SPLITS, 0))[split] += 1
    ok = [d for d, s in zip(videos.column("duration_s").to_pylist(), videos.column("status").to_pylist())
          if s == "ok" and d is not None]
    out = {
        "videos": {"total": videos.num_rows, "ok": status.get("ok", 0),
                   "failed": {k: v for k, v in sorted(status.items()) if k != "ok"}},
        "frames": {"total": frames.num_rows, "by_category": dict(sorted(per_cat.items()))},
        "hours": {"source_ok": round(sum(ok) / 3600, 4), "kept": round(frames.num_rows / fps / 3600, 4)},
        "failures": failures(videos),
        "empty_splits": {v: c for v, c in split_counts(videos, frames).items() if not c["train"] or not c["val"]},
        "repaired": len(repaired or []),
        "repairs": list(repaired or []),
    }
    if scenes is not None:
        reasons = Counter(r for r in scenes.column("reject_reason").to_pylist() if r)
        hints = scenes.column("hint").to_pylist() if "hint" in scenes.column_names else [None] * scenes.num_rows
        out["shots"] = {"total": scenes.num_rows, "kept": sum(scenes.column("keep").to_pylist()),
                        "rejected": dict(sorted(reasons.items())),
                        "hints": [f"{v} #{sc}: {h}" for v, sc, h in zip(scenes.column("video_id").to_pylist(),
                                                                       scenes.column("scene").to_pylist(), hints) if h]}
    return out


def write_report(s: dict, data_dir: Path) -> Path:
    """Write the stats `s` to ``<data_dir>/report/stats.json``; returns that path."""
    path = data_dir / "report" / "stats.json"
    atomic_write_json(path, s)
    return path


def split_warning(video_id: str, counts: dict[str, int], kind: str = "slowtv", split_gap: int | None = None) -> str:
    """The warning for an ``ok`` video left without train or without val frames, naming the options to change."""
    n = sum(counts.values())
    text = f"{video_id}: {counts['train']} train / {counts['val']} val / {counts['gap']} gap of {n} kept frames"
    if kind == "cribstv":
        return text + ": too few kept shots for both splits (--shot-train-frac sets the share that trains)"
    gap = f" ({split_gap} frames each side of the split)" if split_gap is not None else ""
    return (text + f": the gap eats them{gap}; lower --split-gap, trim less (--trim-s, --trim-start-s, "
            "--trim-end-s) or keep more frames (--keep, --every)")


def print_summary(s: dict, dataset: str, console: Console, kind: str = "slowtv", split_gap: int | None = None) -> None:
    """Print the stats `s` of `dataset`: a one-line summary, then videos by status and frames by category.

    Also one line per failed row with the first line of its error, a warning per ``ok`` video that got
    no train or no val frames, and the videos this run repaired (at most `MAX_LISTED` of each; the rest
    are counted).

    Args:
        s: the stats (`stats`).
        dataset: its name.
        console: where to print.
        kind: ``slowtv`` or ``cribstv`` (which options the split warnings name).
        split_gap: the run's ``--split-gap``, quoted in the split warnings.
    """
    v = s["videos"]
    console.print(f"[bold]{dataset}[/]: {v['ok']}/{v['total']} videos ok, {s['frames']['total']} frames, "
                  f"{s['hours']['source_ok']:.2f} h of source video, {s['hours']['kept']:.2f} h kept")
    if "shots" in s:
        sh = s["shots"]
        console.print(f"shots: {sh['kept']}/{sh['total']} kept; rejected: "
                      + (", ".join(f"{k} {n}" for k, n in sh["rejected"].items()) or "none"))
        for hint in sh.get("hints", [])[:MAX_LISTED]:
            console.print(f"[yellow]hint: {escape(hint)}", highlight=False)
        if len(sh.get("hints", [])) > MAX_LISTED:
            console.print(f"[yellow]hint: ... and {len(sh['hints']) - MAX_LISTED} more long shots (see the contact "
                          "sheets)")
    if s.get("index_error"):
        console.print(f"[red]error: {escape(s['index_error'])}", highlight=False)
    if n_disk := v["failed"].get("io_error"):
        console.print(f"[red]error: {n_disk} video{'s' if n_disk > 1 else ''} could not be written (io_error: the disk "
                      "is full or failing); nothing curated was lost: free space and rerun", highlight=False)
    t = Table()
    t.add_column("videos")
    t.add_column("count", justify="right")
    t.add_row("ok", str(v["ok"]))
    for k, n in v["failed"].items():
        t.add_row(f"[red]{k}", str(n))
    console.print(t)
    f = Table()
    f.add_column("frames by category")
    for split in SPLITS:
        f.add_column(split, justify="right")
    for cat, counts in s["frames"]["by_category"].items():
        f.add_row(cat, *(str(counts[x]) for x in SPLITS))
    console.print(f)
    fails = s.get("failures", [])
    for r in fails[:MAX_LISTED]:
        console.print(f"[red]{escape(r['video_id'])}[/]: {r['status']}: {escape(r['error'] or 'no error recorded')}",
                      highlight=False)
    if len(fails) > MAX_LISTED:
        console.print(f"... and {len(fails) - MAX_LISTED} more failed rows (index/videos.parquet has them all)")
    empty = list(s.get("empty_splits", {}).items())
    for vid, counts in empty[:MAX_LISTED]:
        console.print(f"[yellow]warning: {escape(split_warning(vid, counts, kind, split_gap))}", highlight=False)
    if len(empty) > MAX_LISTED:
        console.print(f"[yellow]warning: ... and {len(empty) - MAX_LISTED} more videos without train or val frames")
    repairs = s.get("repairs", [])
    if repairs:
        n = len(repairs)
        console.print(f"[yellow]repaired {n} video{'s' if n > 1 else ''}: committed frames failed the reuse check "
                      "and were extracted again", highlight=False)
        for r in repairs[:MAX_LISTED]:
            console.print(f"[yellow]  {escape(r['video_id'])}: {escape(r['reason'])}", highlight=False)
        if n > MAX_LISTED:
            console.print(f"[yellow]  ... and {n - MAX_LISTED} more (report/stats.json lists them all)")
