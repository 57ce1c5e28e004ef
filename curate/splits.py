"""The authors' split files: written from our index, and a rebuild compared with a published split.

SlowTV (jspenmar/slowtv_monodepth, ``api/data/splits/slow_tv/splits/<split>/{train,val}_files.txt``): one line
per frame, ``<seq> <stem>``. ``seq`` is the video's 5-digit index (its line in the authors' ``urls.txt``, counted
from 0: yt-dlp's autonumber), ``stem`` the 10-digit number of the 10-FPS frame after the start trim, counted from 1
(ffmpeg's ``%010d.png``). Within a video the lines are in stem order; the videos follow each other in the order the
authors' export pool finished them (``underwater/`` runs 00029, ..., 00028), so a published file's order across
videos is not reproducible: we write ascending seq, and the comparison is per video. ``<split>`` is ``all`` and
one folder per top category (``natural``, ``driving``, ``underwater``), written by the same code.

CribsTV (the authors' later code): ``splits/{train,val}_files.txt``, lines ``<seq> <scene> <stem>``, ``scene`` the
shot's 0-based number (10 digits), ``stem`` its 10-FPS frames counted from 1 at the shot's start; videos, shots
and frames in ascending order.

Our stem of a SlowTV frame is ``frame - ceil(trim_start_s * fps) + 1`` (``frame`` is the index on the whole
video's grid, `curate.sampling`); the 100-of-250 rule and the 90 % / 100-frame-gap split are the authors' own, so
a video whose trimmed length matches theirs gives their lines exactly.
"""

from __future__ import annotations

import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.compute as pc

from kbr.curate.index import IndexReadError, read_config, read_index_table
from kbr.curate.manifest import SAFE_NAME
from kbr.curate.sampling import exact
from kbr.curate.util import atomic_write_bytes, atomic_write_json, fsync_dir, tmp_name

MODES = ("train", "val")
SEQ = re.compile(r"^\d{5}$")
LINE = {"slowtv": re.compile(r"^(\d{5}) (\d{10})$"), "cribstv": re.compile(r"^(\d{5}) (\d{10}) (\d{10})$")}
SHAPE = {"slowtv": "'<seq> <stem>' (5 and 10 digits)", "cribstv": "'<seq> <scene> <stem>' (5, 10 and 10 digits)"}
LFS = b"version https://git-lfs.github.com/spec/"
# the authors' SlowTV export settings (export_slow_tv.py), by our config key and option
AUTHORS = (("fps", "--fps", 10.0), ("trim_start_s", "--trim-start-s", 300.0), ("trim_end_s", "--trim-end-s", 300.0),
           ("keep", "--keep", 100), ("every", "--every", 250), ("val_frac", "--val-frac", 0.9),
           ("split_gap", "--split-gap", 100))


class SplitError(ValueError):
    """Bad input (a missing index, a row without seq, a bad published line): one line per problem."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        self.problems = problems


@dataclass
class Video:
    """One video of the index with its split items in order (SlowTV: stems; CribsTV: (scene, stem) pairs)."""

    video_id: str
    seq: str | None
    category: str
    status: str
    error: str | None = None
    trimmed_s: float | None = None  # the probed duration less both trims (SlowTV)
    items: dict[str, list] = field(default_factory=lambda: {m: [] for m in MODES})


@dataclass
class Dataset:
    """A curated dataset as the split files see it."""

    kind: str
    fps: float
    videos: list[Video]
    config: dict = field(default_factory=dict)  # index/config.json: the options it was curated with


def _kind(index: Path, config: dict) -> str:
    return config.get("kind") or ("cribstv" if (index / "scenes.parquet").is_file() else "slowtv")


def load_dataset(data_dir: str | Path) -> Dataset:
    """Read ``DATA_DIR/index/{videos,frames[,scenes]}.parquet`` and ``config.json`` into per-video split items.

    Args:
        data_dir: ``ROOT/<dataset>``, a curated dataset.

    Returns:
        The dataset's kind, grid rate and videos (in index order), ``ok`` ones with their train/val items.

    Raises:
        SplitError: when there is no index there.
    """
    index = Path(data_dir) / "index"
    if not (index / "videos.parquet").is_file() or not (index / "frames.parquet").is_file():
        raise SplitError([f"{index}: no index here (videos.parquet, frames.parquet): give ROOT/<dataset> of a "
                          "curated dataset, or run `kbr curate index` first"])
    config = read_config(index.parent.parent, index.parent.name) or {}
    kind, fps = _kind(index, config), exact(config.get("fps", "10"))
    frames = read_index_table(index / "frames.parquet", columns=["video_id", "segment", "frame", "split"])
    starts = {}
    if kind == "cribstv" and (index / "scenes.parquet").is_file():
        for s in read_index_table(index / "scenes.parquet", columns=["video_id", "scene", "start_s"]).to_pylist():
            starts[(s["video_id"], s["scene"])] = math.ceil(exact(s["start_s"]) * fps)
    videos = []
    for row in read_index_table(index / "videos.parquet").to_pylist():
        v = Video(row["video_id"], row["seq"], (row["category"] or "").lower(), row["status"], row["error"])
        if row["duration_s"] is not None and kind == "slowtv":
            v.trimmed_s = round(max(0.0, row["duration_s"] - (row["trim_start_s"] or 0) - (row["trim_end_s"] or 0)), 3)
        if row["status"] == "ok":
            mine = frames.filter(pc.equal(frames["video_id"], row["video_id"])).sort_by("frame")
            k0 = math.ceil(exact(row["trim_start_s"] or 0) * fps)
            for seg, frame, split in zip(*(mine[c].to_pylist() for c in ("segment", "frame", "split"))):
                if split in v.items:
                    v.items[split].append(frame - k0 + 1 if kind == "slowtv"
                                          else (seg, frame - starts.get((row["video_id"], seg), 0) + 1))
        videos.append(v)
    return Dataset(kind, float(fps), videos, config)


def require_seqs(ds: Dataset, where: Path, missing_ok: bool = False) -> None:
    """Refuse (SplitError, one line a row) rows without a 5-digit ``seq`` (unless `missing_ok`), seqs used twice."""
    problems, seen = [], {}
    for v in ds.videos:
        if not v.seq:
            if missing_ok:
                continue
            problems.append(f"{where}: video {v.video_id!r} has no seq: give its row the authors' 5-digit sequence "
                            "number in the manifest's seq column, then run `kbr curate index`")
        elif not SEQ.match(v.seq):
            problems.append(f"{where}: video {v.video_id!r}: seq {v.seq!r} is not 5 digits (e.g. 00007)")
        elif v.seq in seen:
            problems.append(f"{where}: video {v.video_id!r}: seq {v.seq} is taken by video {seen[v.seq]!r}")
        else:
            seen[v.seq] = v.video_id
        if ds.kind == "slowtv" and v.category and (not SAFE_NAME.match(v.category) or v.category == "all"):
            problems.append(f"{where}: video {v.video_id!r}: category {v.category!r} cannot name a split folder "
                            "(1-64 of a-z 0-9 . _ -, not 'all')")
    if problems:
        raise SplitError(problems)


def format_item(kind: str, seq: str, item) -> str:
    """One line of a split file (without the newline)."""
    return f"{seq} {item:010d}" if kind == "slowtv" else f"{seq} {item[0]:010d} {item[1]:010d}"


def split_files(ds: Dataset) -> dict[str, str]:
    """The split files' text by path relative to the output folder (videos in ascending seq)."""
    videos = sorted((v for v in ds.videos if v.status == "ok"), key=lambda v: v.seq)
    categories = sorted({v.category for v in videos} - {""})
    groups = {"": videos} if ds.kind == "cribstv" else {
        "all": videos, **{c: [v for v in videos if v.category == c] for c in categories}}
    out = {}
    for folder, members in groups.items():
        for mode in MODES:
            lines = [format_item(ds.kind, v.seq, it) for v in members for it in v.items[mode]]
            out[f"{folder}/{mode}_files.txt".lstrip("/")] = "".join(line + "\n" for line in lines)
    return out


def export_splits(data_dir: str | Path, out: str | Path, force: bool = False) -> list[tuple[Path, int]]:
    """Write the index's split as the authors' split files under `out`.

    Args:
        data_dir: ``ROOT/<dataset>``, a curated dataset.
        out: the folder to write (SlowTV: ``all/`` and one folder per category; CribsTV: the two files).
        force: replace split files already there (else they are refused, so a published split is never overwritten).

    Returns:
        ``(path, lines)`` of each file written.

    Raises:
        SplitError: no index, a row without a usable seq, or files already in `out` without `force`.
    """
    ds = load_dataset(data_dir)
    require_seqs(ds, Path(data_dir) / "index" / "videos.parquet")
    files = {Path(out) / rel: text for rel, text in split_files(ds).items()}
    there = [p for p in files if p.exists()]
    if there and not force:
        raise SplitError([f"{p}: already exists: pass --force to replace it" for p in there])
    written = []
    for path, text in files.items():
        atomic_write_bytes(path, text.encode())
        written.append((path, text.count("\n")))
    return written


def _published_files(folder: Path, kind: str) -> dict[str, Path]:
    base = folder / "all" if kind == "slowtv" and (folder / "all").is_dir() else folder
    files = {m: base / f"{m}_files.txt" for m in MODES if (base / f"{m}_files.txt").is_file()}
    if not files:
        raise SplitError([f"{folder}: no train_files.txt or val_files.txt here" +
                          (" (nor in all/)" if kind == "slowtv" else "")])
    return files


def read_split_file(path: Path, kind: str) -> dict[str, list]:
    """A split file's items by seq, in file order; a bad line raises SplitError naming the file and line."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SplitError([f"{path}: cannot read ({e.strerror or e})"]) from None
    if data.startswith(LFS):
        raise SplitError([f"{path}: a Git LFS pointer, not the list: fetch the file itself (git lfs pull)"])
    pattern, by_seq = LINE[kind], {}
    for n, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        m = pattern.match(line.strip())
        if m is None:
            raise SplitError([f"{path}:{n}: expected {SHAPE[kind]}, got {line[:60]!r}"])
        item = int(m.group(2)) if kind == "slowtv" else (int(m.group(2)), int(m.group(3)))
        by_seq.setdefault(m.group(1), []).append(item)
    return by_seq


def _first_diff(ours: dict[str, list], theirs: dict[str, list], modes: list[str]) -> dict | None:
    for mode in modes:
        a, b = ours[mode], theirs.get(mode, [])
        if a != b:
            i = next((j for j, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
            return {"split": mode, "index": i, "ours": a[i] if i < len(a) else None,
                    "published": b[i] if i < len(b) else None}
    return None


def _last_s(items: dict[str, list], fps: float) -> float | None:
    """SlowTV: seconds of trimmed video up to the last kept frame (None for CribsTV's per-shot stems)."""
    stems = [max(items[m]) for m in MODES if items.get(m) and isinstance(items[m][0], int)]
    return round(max(stems) / fps, 3) if stems else None


def check_splits(data_dir: str | Path, published: str | Path) -> dict:
    """Compare the index's split with a published one, video by video (by seq).

    Each curated video with a seq is ``identical``, ``differs`` (both counts per split, the first item that
    differs, and the seconds of trimmed video up to the last kept frame, published beside ours) or
    ``not_published``; a published seq without a curated video is ``missing``. Only the split files present are
    compared (the authors' large train lists may be absent).

    Args:
        data_dir: ``ROOT/<dataset>``, a curated dataset.
        published: the published split folder (SlowTV: ``.../splits`` or ``.../splits/all``; CribsTV: the folder
            of ``train_files.txt`` and ``val_files.txt``).

    Returns:
        The report: ``published``, ``compared`` (the splits read), ``videos`` (one dict each, ``seq``,
        ``video_id``, ``status``, ...), ``counts`` per status, ``no_seq`` (ok videos without a seq, not compared)
        and ``other_options`` (SlowTV: options other than the authors', so the paper's split cannot match).

    Raises:
        SplitError: no index, a bad or unreadable published file.
    """
    ds = load_dataset(data_dir)
    require_seqs(ds, Path(data_dir) / "index" / "videos.parquet", missing_ok=True)
    files = _published_files(Path(published), ds.kind)
    theirs = {mode: read_split_file(path, ds.kind) for mode, path in files.items()}
    modes = [m for m in MODES if m in files]
    by_seq = {v.seq: v for v in ds.videos if v.seq}
    rows = []
    for v in sorted((v for v in ds.videos if v.seq and v.status == "ok"), key=lambda v: v.seq):
        pub = {m: theirs[m].get(v.seq, []) for m in modes}
        row = {"seq": v.seq, "video_id": v.video_id, "category": v.category,
               **{m: {"ours": len(v.items[m]), "published": len(pub[m])} for m in modes}}
        if not any(pub.values()):
            row["status"] = "not_published"
        else:
            diff = _first_diff(v.items, pub, modes)
            row["status"] = "identical" if diff is None else "differs"
            if diff is not None:
                row.update(first_diff=diff, published_s=_last_s(pub, ds.fps),
                           ours_s=_last_s({m: v.items[m] for m in modes}, ds.fps), trimmed_s=v.trimmed_s)
        rows.append(row)
    for seq in sorted({s for m in modes for s in theirs[m]}):
        v = by_seq.get(seq)
        if v is None or v.status != "ok":
            rows.append({"seq": seq, "video_id": v.video_id if v else None, "status": "missing",
                         "reason": f"{v.status}: {v.error}" if v else "no video of the index has this seq",
                         **{m: {"ours": 0, "published": len(theirs[m].get(seq, []))} for m in modes},
                         "published_s": _last_s({m: theirs[m].get(seq, []) for m in modes}, ds.fps)})
    rows.sort(key=lambda r: r["seq"])
    counts = {s: sum(r["status"] == s for r in rows) for s in ("identical", "differs", "missing", "not_published")}
    no_seq = [v.video_id for v in ds.videos if not v.seq and v.status == "ok"]
    other = [f"{opt} {ds.config[key]} (the authors': {value})" for key, opt, value in AUTHORS
             if ds.kind == "slowtv" and key in ds.config and float(ds.config[key]) != value]
    return {"published": str(published), "kind": ds.kind, "compared": modes, "videos": rows, "counts": counts,
            "no_seq": no_seq, "other_options": other}


def report_ok(report: dict) -> bool:
    """True when no video differs and no published seq is missing (``not_published`` ones do not count)."""
    return report["counts"]["differs"] == 0 and report["counts"]["missing"] == 0 and report["counts"]["identical"] > 0


def report_lines(report: dict) -> list[str]:
    """The report as the console shows it: a line per video that is not identical, then the totals."""
    lines = []
    for r in report["videos"]:
        if r["status"] == "identical":
            continue
        counts = ", ".join(f"{m} {r[m]['ours']} ours / {r[m]['published']} published" for m in report["compared"])
        line = f"{r['seq']} {r['video_id'] or '-'}: {r['status']} ({counts})"
        if r["status"] == "differs":
            d = r["first_diff"]
            line += (f"; first difference in {d['split']} at line {d['index'] + 1} of the video: ours "
                     f"{_item_text(d['ours'])}, published {_item_text(d['published'])}")
            if r.get("published_s") is not None and r.get("ours_s") is not None:
                line += f"; last kept frame at {r['ours_s']:.1f} s ours, {r['published_s']:.1f} s published"
        elif r["status"] == "missing":
            line += f"; {r['reason']}"
        lines.append(line)
    if report.get("other_options"):
        lines.append("note: curated with options other than the authors', so the paper's split cannot match: "
                     + ", ".join(report["other_options"]))
    if report.get("no_seq"):
        lines.append(f"not compared, no seq: {', '.join(report['no_seq'])}")
    c = report["counts"]
    lines.append(f"{c['identical']} identical, {c['differs']} differ, {c['missing']} missing, "
                 f"{c['not_published']} not published (compared: {', '.join(report['compared'])})")
    return lines


def _item_text(item) -> str:
    if item is None:
        return "(none: the list ends)"
    return f"{item:010d}" if isinstance(item, int) else f"{item[0]:010d} {item[1]:010d}"


def check_out(path: str | Path) -> Path:
    """Refuse (SplitError, one line) a report path that is empty, a folder, under a file, or an existing file.

    The report never replaces a file: pointed at an index table, a manifest or a published split it would
    destroy it.
    """
    text = str(path)
    path = Path(path)
    if not text.strip() or text in (".", "..") or path.is_dir():
        raise SplitError([f"--out {text!r}: a folder or no name: give the report's file name (JSON)"])
    if os.path.lexists(path):
        raise SplitError([f"--out {path}: already exists: the report never replaces a file; choose a new name"])
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise SplitError([f"--out {path}: {parent} is not a folder"])
    return path


def write_report(report: dict, path: str | Path) -> None:
    """Write the report as JSON to the new file `path` (temporary name, fsync, then a link that never replaces).

    Raises:
        SplitError: `path` exists by now (made while the check ran), or cannot be written.
    """
    path = check_out(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_name(path)
        atomic_write_json(tmp, report)
        try:
            os.link(tmp, path)  # fails on an existing name, unlike rename
        finally:
            tmp.unlink(missing_ok=True)
        fsync_dir(path.parent)
    except FileExistsError:
        raise SplitError([f"--out {path}: already exists: the report never replaces a file"]) from None
    except OSError as e:
        raise SplitError([f"--out {path}: cannot write it ({e.strerror or e})"]) from None


def main(command: str, *args) -> int:
    """The CLI's two commands: ``("export", data, out, force)`` or ``("check", data, published, out)``.

    Prints what it did (errors to stderr, one line each) and returns the exit status: 2 on bad input; export 0;
    check 0 when every video is identical, else 1.
    """
    try:
        if command == "export":
            lines, code = [f"{path}: {n} lines" for path, n in export_splits(*args)], 0
        else:
            data, published, out = args
            if out is not None:
                check_out(out)  # before any work
            report = check_splits(data, published)
            if out is not None:
                write_report(report, out)
            lines = report_lines(report) + ([f"report: {out}"] if out is not None else [])
            code = 0 if report_ok(report) else 1
    except (SplitError, IndexReadError) as e:  # (a table that is not Parquet: one line, no traceback)
        for line in getattr(e, "problems", [str(e)]):
            print(f"error: {line}", file=sys.stderr)
        return 2
    for line in lines:
        print(line)
    return code
