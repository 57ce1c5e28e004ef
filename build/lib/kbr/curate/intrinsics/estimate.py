"""Intrinsics stage: one COLMAP reconstruction per video, accepted only when it is believable.

For each video the stage

1. picks windows of ``n_frames`` consecutive kept frames from one segment or from adjacent segments
   (`candidate_windows`), ranks them by a cheap motion score on 64x36 grey thumbnails (`motion_score`:
   a still camera scores ~0; it is a proxy, since a camera that only rotates also scores high) and keeps the
   best few that do not overlap by more than half (`select_windows`);
2. builds one COLMAP database per window (SIFT, one shared camera, sequential matching) and runs incremental
   mapping for each attempt of the retry plan (`retry_plan`): camera model x focal prior x window, each
   attempt also taking the next seed, until one passes the checks;
3. accepts a model only when enough frames register, the field of view lies in a band and the
   reprojection error is small (`check_camera`); otherwise it records why and falls back to the dataset's
   default K (``k_source = "default"``), or to no K at all (``k_source`` None, fx..cy None) when there is none.

Intrinsics are stored in pixels at the stored frame size: ``fx, fy, cx, cy`` and, in their own keys, the
distortion terms ``k1, k2, p1, p2`` (0.0 for terms the model lacks; None with a default K, whose distortion
is unknown). Nothing is ever written into K's skew slot (`K_matrix`).

The result of a video lands in ``<root>/<dataset>/colmap/<video_id>/intrinsics.json`` (atomic write). A
stored accepted result is reused as it is (rescaled if the frames were re-extracted at another size); a
stored failure is reused only while the inputs, the parameters and the pycolmap version are unchanged.
COLMAP works in a temporary folder beside it that is deleted afterwards, or kept as ``workspace/`` when asked.

All pycolmap calls live in `curate.intrinsics.colmap`.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from kbr.curate.intrinsics import colmap
from kbr.curate.intrinsics.camera import (
    DISTORTION,
    check_camera,
    fov_deg,
    scale_intrinsics,
    split_params,
)
from kbr.curate.intrinsics.plan import IntrinsicsParams, retry_plan
from kbr.curate.intrinsics.windows import Row, candidate_windows, motion_score, select_windows, spread, thumbnail
from kbr.curate.status import StageResult
from kbr.curate.util import TMP_MARK, atomic_write_json, read_json, tmp_name

RESULT = "intrinsics.json"
WORKSPACE = "workspace"

# How far an attempt got, worst first: the overall failure reports the attempt that got furthest.
FAILURES = ("colmap_error", "no_matches", "no_initial_pair", "too_few_registered", "high_reproj_error",
            "implausible_focal")
NOT_STORED = ("io_error", "colmap_unavailable", "missing_frames", "error")  # not the video's fault: retried



@dataclass(frozen=True)
class IntrinsicsTask:
    """One video's intrinsics job (picklable, for a process pool).

    Attributes:
        frames: the video's kept frames as ``(segment, frame, relpath)``, paths relative to `root`.
        width, height: stored frame size in pixels; the result's K refers to it.
        default_K: ``(fx, fy, cx, cy)`` in pixels at the stored size to fall back to, or None.
        threads: CPU threads COLMAP may use, -1 for all (use 1-2 per worker in a pool).
        force: recompute even when an accepted result is stored.
    """

    video_id: str
    root: Path
    dataset: str
    frames: tuple[Row, ...] | list[Row]
    width: int
    height: int
    default_K: tuple[float, float, float, float] | None = None
    params: IntrinsicsParams = IntrinsicsParams()
    keep_workspace: bool = False
    threads: int = -1
    force: bool = False


# ----------------------------------------------------------------------------------------------- pure parts


def out_dir(root: Path, dataset: str, video_id: str) -> Path:
    """A video's COLMAP folder: ``<root>/<dataset>/colmap/<video_id>``."""
    return Path(root) / dataset / "colmap" / video_id


def task_key(task: IntrinsicsTask, version: str | None) -> str:
    """Fingerprint of everything that decides the outcome: parameters, frames, size, pycolmap version."""
    blob = json.dumps({"params": asdict(task.params), "frames": [list(r) for r in task.frames],
                       "size": [task.width, task.height], "colmap": version}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def with_default_k(result: dict, default_K: tuple | None) -> dict:
    """A failed result with the fallback filled in: the default K, or no K at all."""
    out = {**result, "camera_model": None, **dict.fromkeys(DISTORTION)}
    if default_K is None:
        return {**out, "k_source": None, "fx": None, "fy": None, "cx": None, "cy": None}
    fx, fy, cx, cy = (float(v) for v in default_K)
    return {**out, "k_source": "default", "fx": fx, "fy": fy, "cx": cx, "cy": cy}


def best_failure(attempts: list[dict]) -> dict:
    """The attempt that got furthest (by `FAILURES` rank, then registered frames)."""
    return max(attempts, key=lambda a: (FAILURES.index(a["status"]) if a["status"] in FAILURES else -1,
                                        a.get("n_registered") or 0))


# ------------------------------------------------------------------------------------------------- the worker


def read_result(root: Path, dataset: str, video_id: str) -> dict | None:
    """The stored result of a video, or None when there is none (or it is unreadable)."""
    return read_json(out_dir(root, dataset, video_id) / RESULT)


def read_frames(root: Path, dataset: str, video_id: str) -> tuple[list[Row], int, int]:
    """A video's kept frames from the frame stage's part file.

    Returns:
        (rows sorted by (segment, frame), width, height); ([], 0, 0) when the part has no rows.
    """
    import pyarrow.parquet as pq

    from kbr.curate.frames import PART  # avoid loading PyAV for pure callers

    table = pq.read_table(Path(root) / dataset / "frames" / video_id / PART).to_pylist()
    if not table:
        return [], 0, 0
    rows = sorted((int(r["segment"]), int(r["frame"]), str(r["path"])) for r in table)
    return rows, int(table[0]["width"]), int(table[0]["height"])


def _score_windows(task: IntrinsicsTask, rows: list[Row], windows: list[tuple[int, int]],
                   n_samples: int = 8) -> list[tuple[tuple[int, int], float]]:
    out = []
    for lo, hi in windows:
        idx = spread(list(range(lo, hi)), n_samples)
        out.append(((lo, hi), motion_score([thumbnail(task.root / rows[i][2]) for i in idx])))
    return out


def _base_result(task: IntrinsicsTask, key: str | None, version: str | None) -> dict:
    return {"video_id": getattr(task, "video_id", None), "status": "ok", "error": None, "k_source": None,
            "fx": None, "fy": None, "cx": None, "cy": None, "camera_model": None, **dict.fromkeys(DISTORTION),
            "params": None, "width": getattr(task, "width", None), "height": getattr(task, "height", None),
            "hfov_deg": None,
            "n_registered": 0, "n_images": 0, "seed": None, "focal_prior": None, "focal_prior_px": None,
            "mean_reproj_error": None, "window": None, "attempts": [], "runtime_s": 0.0, "key": key,
            "colmap_version": version, "device": None, "cached": False}


def _run_attempt(task: IntrinsicsTask, db: Path, out: Path, names: list[str], model: str, focal_px: float,
                 seed: int) -> dict:
    """One mapping, checked. Returns the attempt record (status, K at the stored size, counts)."""
    p, t0 = task.params, time.monotonic()
    rec = {"model": model, "focal_prior_px": round(focal_px, 3), "seed": seed, "status": None, "error": None,
           "n_registered": 0, "fx": None, "fy": None, "cx": None, "cy": None, "mean_reproj_error": None}
    try:
        colmap.set_camera(db, model, focal_px)
        mapped = colmap.map_incremental(db, task.root, out, seed=seed, num_threads=task.threads,
                                        max_runtime_s=p.max_mapping_s, ba_global_ratio=p.ba_global_ratio,
                                        refine_principal_point=p.refine_principal_point)
    except colmap.ColmapError as e:
        return {**rec, "status": "colmap_error", "error": str(e), "runtime_s": round(time.monotonic() - t0, 2)}
    if mapped is None:
        return {**rec, "status": "no_initial_pair", "error": "the mapper found no initial image pair",
                "runtime_s": round(time.monotonic() - t0, 2)}
    k = scale_intrinsics(split_params(mapped.model, mapped.params), (mapped.width, mapped.height),
                         (task.width, task.height))
    status, error = check_camera(k, (task.width, task.height), len(mapped.registered), len(names),
                                 mapped.mean_reproj_error, p)
    return {**rec, **k, "status": status, "error": error, "camera_model": mapped.model,
            "params": list(mapped.params), "n_registered": len(mapped.registered), "n_models": mapped.n_models,
            "mean_reproj_error": round(mapped.mean_reproj_error, 4), "runtime_s": round(time.monotonic() - t0, 2)}


def _estimate(task: IntrinsicsTask, result: dict, work: Path) -> dict:
    p = task.params
    rows = sorted((int(s), int(f), str(path)) for s, f, path in task.frames)
    if len(rows) < p.min_frames:
        return {**result, "status": "too_few_frames", "error": f"{len(rows)} kept frames, need {p.min_frames}"}
    missing = [r[2] for r in rows if not (task.root / r[2]).is_file()]
    if missing:
        return {**result, "status": "missing_frames", "error": f"{len(missing)} frame files missing, e.g. {missing[0]}"}
    candidates = [w for w in candidate_windows(rows, p.n_frames) if w[1] - w[0] >= p.min_frames]
    if not candidates:
        return {**result, "status": "too_few_frames",
                "error": f"no run of {p.min_frames} frames in adjacent segments"}
    scored = _score_windows(task, rows, spread(candidates, p.motion_candidates))
    windows = select_windows(scored, p)
    if not windows:
        best = max(s for _, s in scored)
        return {**result, "status": "no_parallax",
                "error": f"best window motion score {best:.4f} < min_motion {p.min_motion}"}
    colmap.quiet()
    longer = max(task.width, task.height)
    dbs: dict[int, Path | None] = {}
    attempts: list[dict] = []
    accepted = None
    for i, a in enumerate(retry_plan(p, len(windows))):
        lo, hi = windows[a.window]
        names = [r[2] for r in rows[lo:hi]]
        info = {"attempt": i, "window": a.window, "first_frame": rows[lo][1], "last_frame": rows[hi - 1][1],
                "focal_prior": a.focal_prior}
        if a.window not in dbs:
            dbs[a.window], fail = _prepare(task, work / f"w{a.window}", names, a.seed)
            if fail:
                attempts.append({**info, **fail, "model": a.model, "seed": a.seed})
                continue
        if dbs[a.window] is None:
            continue  # this window's matching already failed: no point mapping it again
        rec = _run_attempt(task, dbs[a.window], work / f"w{a.window}" / f"a{i}", names, a.model,
                           a.focal_prior * longer, a.seed)
        attempts.append({**info, **rec})
        if rec["status"] == "ok":
            accepted = attempts[-1]
            break
    if accepted and p.bootstrap and accepted["model"] != p.models[0]:
        lo, hi = windows[accepted["window"]]
        names = [r[2] for r in rows[lo:hi]]
        rec = _run_attempt(task, dbs[accepted["window"]], work / f"w{accepted['window']}" / "bootstrap", names,
                           p.models[0], accepted["fx"] if task.width >= task.height else accepted["fy"],
                           accepted["seed"])
        info = {k: accepted[k] for k in ("window", "first_frame", "last_frame")}
        attempts.append({**info, **rec, "attempt": len(attempts), "focal_prior": None, "bootstrap": True})
        if rec["status"] == "ok":
            accepted = attempts[-1]
    result.update(attempts=attempts, device="cuda" if colmap.has_gpu() else "cpu")
    if accepted is None:
        best = best_failure(attempts)
        counts: dict[str, int] = {}
        for a in attempts:
            counts[a["status"]] = counts.get(a["status"], 0) + 1
        summary = ", ".join(f"{n} {s}" for s, n in counts.items())
        return {**result, "status": best["status"], "n_registered": best.get("n_registered") or 0,
                "n_images": windows[best["window"]][1] - windows[best["window"]][0],
                "error": f"{len(attempts)} attempts ({summary}); furthest: {best['error']}"}
    lo, hi = windows[accepted["window"]]
    k = {name: accepted[name] for name in ("fx", "fy", "cx", "cy", *DISTORTION)}
    return {**result, **k, "status": "ok", "error": None, "k_source": "colmap", "camera_model": accepted["model"],
            "params": accepted["params"], "hfov_deg": round(fov_deg(k["fx"], task.width), 3),
            "n_registered": accepted["n_registered"], "n_images": hi - lo, "seed": accepted["seed"],
            "focal_prior": accepted["focal_prior"], "focal_prior_px": accepted["focal_prior_px"],
            "mean_reproj_error": accepted["mean_reproj_error"],
            "window": {"first_frame": rows[lo][1], "last_frame": rows[hi - 1][1],
                       "segments": sorted({r[0] for r in rows[lo:hi]})}}


def _prepare(task: IntrinsicsTask, wdir: Path, names: list[str], seed: int) -> tuple[Path | None, dict | None]:
    """Build one window's database; returns (db, None), or (None, failure record) when it cannot be mapped."""
    p, t0 = task.params, time.monotonic()
    wdir.mkdir(parents=True, exist_ok=True)
    db = wdir / "database.db"
    try:
        stats = colmap.extract_and_match(db, task.root, names, max_image_size=p.max_image_size,
                                         max_num_features=p.max_num_features, overlap=p.overlap,
                                         num_threads=task.threads, seed=seed)
    except colmap.ColmapError as e:
        return None, {"status": "colmap_error", "error": str(e), "runtime_s": round(time.monotonic() - t0, 2)}
    if stats.n_verified_pairs == 0:
        return None, {"status": "no_matches", "error": f"no verified image pair among {stats.n_images} images",
                      "runtime_s": round(time.monotonic() - t0, 2)}
    return db, None


def estimate_video(task: IntrinsicsTask) -> StageResult:
    """Estimate one video's intrinsics; never raises, failures are status values.

    Returns:
        The result dict (see the module docstring), also written to ``colmap/<video_id>/intrinsics.json``
        unless the failure is transient (`NOT_STORED`). ``cached`` tells whether it came from disk.
    """
    try:
        return _estimate_video(task)
    except Exception as e:  # a bug or a malformed task must not stop the other videos; keep it in the row
        result = {**_base_result(task, None, None), "status": "error", "error": f"{type(e).__name__}: {e}"}
        return with_default_k(result, getattr(task, "default_K", None))


def _estimate_video(task: IntrinsicsTask) -> dict:
    t0 = time.monotonic()
    version = colmap.available()
    key = task_key(task, version)
    folder = out_dir(task.root, task.dataset, task.video_id)
    stored = None if task.force else read_result(task.root, task.dataset, task.video_id)
    if stored and stored.get("status") == "ok" and stored.get("k_source") == "colmap":
        return _reuse_accepted(stored, task)
    if stored and stored.get("key") == key:
        return {**with_default_k(stored, task.default_K), "cached": True}
    result = _base_result(task, key, version)
    if version is None:
        result.update(status="colmap_unavailable", error="pycolmap is not installed: pip install 'kbr[colmap]'")
    else:
        work = None
        try:
            for stale in folder.glob(f"{TMP_MARK}*-{WORKSPACE}"):  # left by a killed run
                shutil.rmtree(stale, ignore_errors=True)
            work = tmp_name(folder / WORKSPACE)
            work.mkdir(parents=True)
            result = _estimate(task, result, work)
            if task.keep_workspace:
                shutil.rmtree(folder / WORKSPACE, ignore_errors=True)
                work.replace(folder / WORKSPACE)
        except OSError as e:  # disk full, permissions: not the video's fault, so not stored
            result.update(status="io_error", error=f"{type(e).__name__}: {e}")
        finally:
            if work is not None:
                shutil.rmtree(work, ignore_errors=True)
    result["runtime_s"] = round(time.monotonic() - t0, 2)
    if result["status"] != "ok":
        result = with_default_k(result, task.default_K)
    if result["status"] not in NOT_STORED:
        try:
            atomic_write_json(folder / RESULT, result)
        except OSError as e:
            result.update(status="io_error", error=f"writing {RESULT}: {type(e).__name__}: {e}")
    return result


def _reuse_accepted(stored: dict, task: IntrinsicsTask) -> dict:
    """A stored accepted result, rescaled when the frames are now stored at another size."""
    out = {**stored, "cached": True}
    size = (stored["width"], stored["height"])
    if size != (task.width, task.height) and task.width and task.height:
        out.update(scale_intrinsics(stored, size, (task.width, task.height)), width=task.width, height=task.height)
    return out
