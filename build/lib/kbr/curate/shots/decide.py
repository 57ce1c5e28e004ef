"""CribsTV shot decisions: apply the automatic verdicts and a person's rejects file to detected shots.

Pure functions over the records `curate.shots.detect.detect_video` wrote; the pipeline uses them both to
choose the frames to extract and to build ``scenes.parquet``, so the two always agree.
"""

from __future__ import annotations

import csv
from pathlib import Path

from kbr.curate.manifest import SAFE_ID, ManifestError, csv_rows
from kbr.curate.shots.detect import Thresholds, verdict

REJECT_COLUMNS = ("video_id", "scene", "reason")


def read_rejects(path: Path) -> dict[tuple[str, int], str]:
    """``video_id,scene,reason`` rows -> {(video_id, scene): reason}; bad rows raise ManifestError."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ManifestError([f"{path}: cannot read rejects file ({e.strerror or e})"]) from None
    try:
        lines = data.decode("utf-8-sig").splitlines()
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise ManifestError([f"{path}:{line}: not UTF-8 text (byte 0x{data[e.start]:02x}); save the rejects file "
                             "as UTF-8"]) from None
    numbered = [(i, ln) for i, ln in enumerate(lines, start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        return {}
    reader = csv.DictReader([ln for _, ln in numbered])
    header = [h.strip() for h in reader.fieldnames or []]
    if missing := [c for c in REJECT_COLUMNS[:2] if c not in header]:
        raise ManifestError([f"{path}:{numbered[0][0]}: missing column(s): {', '.join(missing)}"])
    reader.fieldnames = header
    out, problems = {}, []
    for line, raw in csv_rows(reader, path, numbered):
        vid, scene = (raw.get("video_id") or "").strip(), (raw.get("scene") or "").strip()
        if not SAFE_ID.match(vid):
            problems.append(f"{path}:{line}: video_id {vid!r} is not a safe file name")
        elif not scene.isdigit():
            problems.append(f"{path}:{line}: scene {scene!r} is not a shot number (0, 1, ...)")
        else:
            out[(vid, int(scene))] = (raw.get("reason") or "").strip() or "manual"
    if problems:
        raise ManifestError(problems)
    return out


def decide(video_id: str, shots: list[dict], thresholds: Thresholds,
           rejects: dict[tuple[str, int], str]) -> list[dict]:
    """Each detected shot with ``keep`` and ``reject_reason`` (automatic first, then ``manual``).

    A shot rejected as ``static`` loses its missed-cut hint: a camera that does not move has no cut worth
    finding, and "try --detector content" would send the user after one.
    """
    out = []
    for shot in shots:
        reason = verdict(shot, thresholds)
        if reason is None and (video_id, shot["scene"]) in rejects:
            reason = "manual"
        hint = {"hint": None, "try_threshold": None} if reason == "static" and shot.get("hint") else {}
        out.append({**shot, **hint, "keep": reason is None, "reject_reason": reason,
                    "note": rejects.get((video_id, shot["scene"]))})
    return out


def kept_bounds(decided: list[dict]) -> tuple[tuple[int, float, float], ...]:
    """(scene, start_s, end_s) of the kept shots, in time order: what the frame stage extracts."""
    return tuple((s["scene"], s["start_s"], s["end_s"]) for s in decided if s["keep"])


def unknown_rejects(rejects: dict[tuple[str, int], str], shots_by_video: dict[str, int]) -> list[str]:
    """Rejects naming a video not in the manifest or a shot it does not have (shown as warnings)."""
    msgs = []
    for (vid, scene) in sorted(rejects):
        if vid not in shots_by_video:
            msgs.append(f"rejects: video {vid!r} is not in the manifest (or has no detected shots)")
        elif scene >= shots_by_video[vid]:
            msgs.append(f"rejects: video {vid!r} has {shots_by_video[vid]} shots, no shot {scene}")
    return msgs
