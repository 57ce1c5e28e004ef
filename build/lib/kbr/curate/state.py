"""What is known about each manifest row from disk: the records earlier stages committed.

Every stage and the index read a row's state through `plans`, so they agree on what is done: a row can be
extracted when its download is ``ok`` (and, for CribsTV, its shots are detected with the current settings).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from kbr.curate.config import CurateConfig
from kbr.curate.executor import console
from kbr.curate.frames import FrameParams
from kbr.curate.manifest import ManifestRow
from kbr.curate.shots.decide import decide, kept_bounds, read_rejects, unknown_rejects
from kbr.curate.status import OK
from kbr.curate.util import read_json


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
    """The state of one row: its download record and, for CribsTV, its shot verdicts (`rejects`: manual)."""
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
                    "shots`")
    if found["status"] != OK:
        return Plan(row, rec, found["status"], found["error"])
    shots = decide(row.video_id, found["shots"], cfg.thresholds, rejects)
    return Plan(row, rec, OK, None, cfg.frame_params(row, rec.get("sha256", ""), kept_bounds(shots)), shots)


def plans(rows: list[ManifestRow], cfg: CurateConfig, warn: bool = False) -> list[Plan]:
    """The state of every row; `warn`: print the manual rejects that match no detected shot."""
    rejects = read_rejects(cfg.rejects) if cfg.rejects and cfg.kind == "cribstv" else {}
    out = [plan(row, cfg, rejects) for row in rows]
    if rejects and warn:
        for msg in unknown_rejects(rejects, {p.row.video_id: len(p.shots) for p in out if p.shots}):
            console.print(f"[yellow]warning: {msg}")
    return out
