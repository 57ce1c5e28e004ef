"""COLMAP intrinsics: pure parts (windows, retry plan, checks, K handling), resume, and the real pycolmap run."""

from __future__ import annotations

import pickle
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kbr.curate.intrinsics import colmap
from kbr.curate.intrinsics.camera import K_matrix, check_camera, scale_intrinsics, split_params
from kbr.curate.intrinsics.estimate import (
    RESULT,
    WORKSPACE,
    IntrinsicsParams,
    IntrinsicsTask,
    estimate_video,
    out_dir,
    read_frames,
    read_result,
    retry_plan,
    task_key,
    with_default_k,
)
from kbr.curate.intrinsics.windows import candidate_windows, motion_score, select_windows
from kbr.curate.util import TMP_MARK, atomic_write_json
from kbr.eval.synth.room import render_room

DEFAULT_K = (400.0, 400.0, 320.0, 180.0)


def rows_for(segments: dict[int, int]) -> list[tuple[int, int, str]]:
    """Rows of a fake video: segment -> number of frames, on the SlowTV grid."""
    return [(s, s * 250 + j, f"d/frames/v/{s:04d}/{s * 250 + j:07d}.jpg") for s, n in segments.items()
            for j in range(n)]


# ------------------------------------------------------------------------------------------------ windows


def test_windows_span_adjacent_segments_only():
    rows = rows_for({0: 100, 1: 100, 2: 100, 4: 100})  # segment 3 is missing: never bridge 2 -> 4
    wins = candidate_windows(rows, 200)
    assert wins and all(hi - lo == 200 for lo, hi in wins if hi <= 300)
    for lo, hi in wins:
        segs = [r[0] for r in rows[lo:hi]]
        assert all(b - a <= 1 for a, b in zip(segs, segs[1:]))
    assert (0, 200) in wins and (100, 300) in wins
    assert (300, 400) in wins  # the lone segment 4 is a (short) window of its own


def test_windows_in_a_long_segment_slide_by_half():
    rows = rows_for({7: 500})
    assert candidate_windows(rows, 200) == [(0, 200), (100, 300), (200, 400), (300, 500)]
    assert candidate_windows(rows_for({0: 50}), 200) == [(0, 50)]


def test_select_windows_drops_short_and_still_and_avoids_overlap():
    p = IntrinsicsParams(n_frames=200, min_frames=30, n_windows=2, min_motion=0.01)
    scored = [((0, 200), 0.05), ((100, 300), 0.09), ((200, 400), 0.06), ((400, 420), 0.5), ((500, 700), 0.001)]
    assert select_windows(scored, p) == [(100, 300), (200, 400)]  # 50 % overlap is allowed, more is not
    p1 = replace(p, n_windows=3)
    assert select_windows(scored, p1) == [(100, 300), (200, 400), (0, 200)]
    assert select_windows([((0, 200), 0.001)], p) == []


def test_motion_score_is_zero_for_a_still_camera():
    rng = np.random.default_rng(0)
    img = rng.random((36, 64), dtype=np.float32)
    assert motion_score([img, img, img + 0.1]) == pytest.approx(0.0, abs=1e-6)  # exposure change is not motion
    assert motion_score([img, np.roll(img, 3, axis=1), np.roll(img, 6, axis=1)]) > 0.1


# --------------------------------------------------------------------------------------------- retry plan


def test_retry_plan_order_and_budget():
    p = IntrinsicsParams(max_attempts=12)
    plan = retry_plan(p, n_windows=2)
    assert len(plan) == 12
    first = plan[0]
    assert (first.window, first.model, first.focal_prior, first.seed) == (0, "SIMPLE_RADIAL", 0.8, 42)
    assert [(a.model, a.focal_prior) for a in plan[:6]] == [(m, f) for f in (0.8, 1.2, 0.5)
                                                             for m in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE")]
    assert {a.window for a in plan[6:]} == {1}
    assert {a.seed for a in plan} == set(p.seeds)  # the five paper seeds all get used
    full = retry_plan(replace(p, max_attempts=1000), n_windows=1)
    assert len(full) == 6 * 5 and len({(a.model, a.focal_prior, a.seed) for a in full}) == 30


def test_params_are_validated():
    with pytest.raises(ValueError, match="models"):
        IntrinsicsParams(models=("FISHEYE_9000",))
    with pytest.raises(ValueError, match="fov"):
        IntrinsicsParams(fov_deg=(100.0, 20.0))


# ------------------------------------------------------------------------------------ K and distortion


def test_distortion_has_its_own_keys_never_the_skew_slot():
    k = split_params("SIMPLE_RADIAL", (500.0, 320.0, 180.0, -0.12))
    assert k == {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 180.0, "k1": -0.12, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    K = K_matrix(k)
    assert K[0, 1] == 0.0 and K[1, 0] == 0.0 and K[2].tolist() == [0, 0, 1]
    assert -0.12 not in K
    k = split_params("OPENCV", (510.0, 505.0, 321.0, 181.0, 0.1, -0.02, 0.001, 0.002))
    assert (k["fx"], k["fy"], k["k2"], k["p2"]) == (510.0, 505.0, -0.02, 0.002)
    assert split_params("SIMPLE_PINHOLE", (500.0, 320.0, 180.0))["k1"] == 0.0
    with pytest.raises(ValueError):
        split_params("PINHOLE", (500.0, 320.0, 180.0))
    assert K_matrix(with_default_k({}, None)) is None


def test_k_scales_to_the_stored_size():
    k = split_params("SIMPLE_RADIAL", (1000.0, 640.0, 360.0, 0.05))
    s = scale_intrinsics(k, (1280, 720), (640, 360))
    assert (s["fx"], s["fy"], s["cx"], s["cy"], s["k1"]) == (500.0, 500.0, 320.0, 180.0, 0.05)


def test_acceptance_checks():
    p = IntrinsicsParams(min_registered_frac=0.5, min_registered=20, fov_deg=(30.0, 140.0))
    good = split_params("SIMPLE_PINHOLE", (500.0, 320.0, 180.0))
    assert check_camera(good, (640, 360), 100, 200, 0.5, p) == ("ok", None)
    assert check_camera(good, (640, 360), 99, 200, 0.5, p)[0] == "too_few_registered"
    assert check_camera(good, (640, 360), 19, 30, 0.5, p)[0] == "too_few_registered"  # absolute floor
    runaway = split_params("SIMPLE_RADIAL", (2200.0, 320.0, 180.0, 0.0))  # the 1.2x-prior failure mode
    status, error = check_camera(runaway, (640, 360), 200, 200, 0.5, p)
    assert status == "implausible_focal" and "16.6 deg" in error
    assert check_camera(split_params("SIMPLE_PINHOLE", (50.0, 320.0, 180.0)), (640, 360), 200, 200, 0.5,
                        p)[0] == "implausible_focal"
    assert check_camera(split_params("PINHOLE", (500.0, 600.0, 320.0, 180.0)), (640, 360), 200, 200, 0.5,
                        p)[0] == "implausible_focal"
    assert check_camera(good, (640, 360), 200, 200, 3.0, p)[0] == "high_reproj_error"
    portrait = split_params("SIMPLE_PINHOLE", (500.0, 180.0, 320.0))
    assert check_camera(portrait, (360, 640), 200, 200, 0.5, p) == ("ok", None)  # FOV across the longer side


def test_fallback_is_default_k_or_nothing():
    r = with_default_k({"status": "no_initial_pair", "k1": 0.3}, DEFAULT_K)
    assert (r["k_source"], r["fx"], r["cy"], r["k1"], r["camera_model"]) == ("default", 400.0, 180.0, None, None)
    r = with_default_k({"status": "no_initial_pair"}, None)
    assert r["k_source"] is None and r["fx"] is None and r["cx"] is None


# --------------------------------------------------------------------------------- worker without COLMAP


def task_for(root, rows, **kw) -> IntrinsicsTask:
    kw.setdefault("params", IntrinsicsParams(n_frames=60, min_frames=10))
    return IntrinsicsTask("vid", root, "d", rows, 640, 360, default_K=DEFAULT_K, **kw)


def test_task_is_picklable(tmp_path):
    task = task_for(tmp_path, rows_for({0: 3}))
    assert pickle.loads(pickle.dumps(task)) == task


def test_too_few_frames_falls_back_and_is_stored(tmp_path):
    r = estimate_video(task_for(tmp_path, rows_for({0: 5})))
    assert (r["status"], r["k_source"], r["fx"]) == ("too_few_frames", "default", 400.0)
    assert read_result(tmp_path, "d", "vid")["status"] == "too_few_frames"


def test_stored_failure_is_reused_until_inputs_change(tmp_path, monkeypatch):
    task = task_for(tmp_path, rows_for({0: 5}))
    assert not estimate_video(task)["cached"]
    again = estimate_video(replace(task, default_K=(300.0, 300.0, 320.0, 180.0)))
    assert again["cached"] and again["status"] == "too_few_frames" and again["fx"] == 300.0  # fallback re-applied
    changed = replace(task, params=IntrinsicsParams(n_frames=60, min_frames=4))
    assert task_key(changed, "x") != task_key(task, "x")
    (tmp_path / "d" / "frames").mkdir(parents=True)  # the frames do not exist: the rerun really looked
    r = estimate_video(changed)
    assert not r["cached"] and r["status"] == "missing_frames"
    assert read_result(tmp_path, "d", "vid")["status"] == "too_few_frames"  # transient failures aren't stored


def test_accepted_result_is_reused_and_rescaled(tmp_path, monkeypatch):
    stored = {"video_id": "vid", "status": "ok", "k_source": "colmap", "fx": 1000.0, "fy": 1000.0, "cx": 640.0,
              "cy": 360.0, "k1": 0.01, "width": 1280, "height": 720, "key": "old"}
    atomic_write_json(out_dir(tmp_path, "d", "vid") / RESULT, stored)

    def boom(*a, **k):
        raise AssertionError("COLMAP must not run for an accepted video")

    monkeypatch.setattr(colmap, "extract_and_match", boom)
    r = estimate_video(task_for(tmp_path, rows_for({0: 100})))
    assert r["cached"] and (r["fx"], r["cx"], r["cy"], r["k1"], r["width"]) == (500.0, 320.0, 180.0, 0.01, 640)


def test_missing_pycolmap_is_a_status_not_a_crash(tmp_path, monkeypatch):
    monkeypatch.setattr(colmap, "available", lambda: None)
    r = estimate_video(task_for(tmp_path, rows_for({0: 100})))
    assert r["status"] == "colmap_unavailable" and "pip install" in r["error"] and r["k_source"] == "default"
    assert read_result(tmp_path, "d", "vid") is None


def test_a_malformed_task_is_a_status_not_a_crash(tmp_path):
    r = estimate_video(task_for(tmp_path, [("not-a-segment", 0, "x.jpg")] * 40))
    assert r["status"] == "error" and "ValueError" in r["error"] and r["k_source"] == "default"


@pytest.fixture()
def small_room(tmp_path):
    """30 tiny frames: enough for the worker's window choice; COLMAP itself is faked in these tests."""
    return render_room(tmp_path, n_frames=30, size=(160, 90), f=125.0)


def fake_colmap(monkeypatch, mapper, verified: int = 50) -> list:
    """Replace the adapter: matching finds `verified` pairs, mapping returns ``mapper(model, focal_px)``."""
    calls = []
    camera = {}
    monkeypatch.setattr(colmap, "available", lambda: "fake")
    monkeypatch.setattr(colmap, "extract_and_match", lambda db, root, names, **kw: (
        db.touch(), colmap.MatchStats(len(names), verified, 500, False))[1])
    monkeypatch.setattr(colmap, "set_camera", lambda db, model, focal: camera.update(model=model, focal=focal))

    def map_incremental(db, root, out, *, seed, **kw):
        calls.append((camera["model"], round(camera["focal"], 1), seed))
        return mapper(camera["model"], camera["focal"])

    monkeypatch.setattr(colmap, "map_incremental", map_incremental)
    return calls


def mapped(model, params, n=30):
    return colmap.Mapped(model, 160, 90, tuple(params), tuple(f"im{i}" for i in range(n)), 1, 1000, 0.3)


def test_retries_past_a_runaway_focal_and_bootstraps_the_preferred_model(small_room, monkeypatch):
    def mapper(model, focal):
        if model == "SIMPLE_RADIAL" and focal > 150:  # started from the 1.2x prior: runs off, like the 1.2x case
            return mapped(model, (550.0, 80.0, 45.0, 0.0))
        if model == "SIMPLE_PINHOLE":
            return mapped(model, (124.0, 80.0, 45.0))
        return mapped(model, (125.5, 80.0, 45.0, -0.01))  # radial started near the truth

    calls = fake_colmap(monkeypatch, mapper)
    seq = small_room
    rows, w, h = read_frames(seq.root, seq.dataset, seq.video_id)
    params = IntrinsicsParams(n_frames=30, min_frames=10, min_registered=10, focal_priors=(1.2, 0.8))
    r = estimate_video(IntrinsicsTask(seq.video_id, seq.root, seq.dataset, rows, w, h, DEFAULT_K, params))
    assert [a["status"] for a in r["attempts"]] == ["implausible_focal", "ok", "ok"]
    assert calls == [("SIMPLE_RADIAL", 192.0, 42), ("SIMPLE_PINHOLE", 192.0, 195), ("SIMPLE_RADIAL", 124.0, 195)]
    assert r["attempts"][-1]["bootstrap"] and r["camera_model"] == "SIMPLE_RADIAL"
    assert (r["status"], r["k_source"], r["fx"], r["k1"], r["seed"]) == ("ok", "colmap", 125.5, -0.01, 195)


def test_failures_report_the_attempt_that_got_furthest(small_room, monkeypatch):
    calls = fake_colmap(monkeypatch, lambda model, focal: mapped(model, (focal, 80.0, 45.0, 0.0)[:3 + (
        model == "SIMPLE_RADIAL")], n=5 if focal > 150 else 12))
    seq = small_room
    rows, w, h = read_frames(seq.root, seq.dataset, seq.video_id)
    params = IntrinsicsParams(n_frames=30, min_frames=10, min_registered=20, max_attempts=4)
    r = estimate_video(IntrinsicsTask(seq.video_id, seq.root, seq.dataset, rows, w, h, None, params))
    assert len(calls) == 4 and r["status"] == "too_few_registered" and r["n_registered"] == 12
    assert r["error"].startswith("4 attempts (4 too_few_registered)") and r["k_source"] is None


def test_a_window_without_matches_is_not_mapped(small_room, monkeypatch):
    calls = fake_colmap(monkeypatch, lambda *a: pytest.fail("must not map"), verified=0)
    seq = small_room
    rows, w, h = read_frames(seq.root, seq.dataset, seq.video_id)
    params = IntrinsicsParams(n_frames=30, min_frames=10)
    r = estimate_video(IntrinsicsTask(seq.video_id, seq.root, seq.dataset, rows, w, h, DEFAULT_K, params))
    assert (r["status"], len(r["attempts"]), calls) == ("no_matches", 1, [])
    assert r["k_source"] == "default"


# ------------------------------------------------------------------------------------- the real pycolmap


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    pytest.importorskip("pycolmap")
    # the principal point sits off centre (by 2 % and 1.7 %), so recovering it within 3 % is a real check
    return render_room(tmp_path_factory.mktemp("room"), n_frames=60, segment_len=40, principal_point=(333.0, 174.0))


def test_recovers_a_known_pinhole_camera(room):
    rows, w, h = read_frames(room.root, room.dataset, room.video_id)
    assert rows == list(room.rows) and (w, h) == (640, 360)
    params = IntrinsicsParams(n_frames=60, refine_principal_point=True)
    task = IntrinsicsTask(room.video_id, room.root, room.dataset, rows, w, h, DEFAULT_K, params, keep_workspace=True)
    r = estimate_video(task)
    assert r["status"] == "ok", r["error"]
    assert r["k_source"] == "colmap" and r["camera_model"] in params.models
    assert r["fx"] == pytest.approx(500.0, rel=0.03) and r["fy"] == pytest.approx(500.0, rel=0.03)
    assert abs(r["cx"] - 333.0) < 0.03 * 640 and abs(r["cy"] - 174.0) < 0.03 * 360
    assert abs(r["cx"] - 333.0) < 6.5 and abs(r["cy"] - 174.0) < 3.0  # closer to the truth than the centre is
    assert r["n_registered"] >= 30 and r["n_images"] == 60 and r["window"]["segments"] == [0, 1]
    assert r["seed"] in params.seeds and r["attempts"][-1]["status"] == "ok"
    assert K_matrix(r)[0, 1] == 0.0 and "k1" in r
    folder = out_dir(room.root, room.dataset, room.video_id)
    assert (folder / RESULT).is_file() and (folder / WORKSPACE / "w0" / "database.db").is_file()
    assert not list(folder.glob(f"{TMP_MARK}*"))
    # resume: the accepted result comes back from disk, COLMAP does not run
    again = estimate_video(replace(task, keep_workspace=False))
    assert again["cached"] and again["fx"] == r["fx"]


def test_static_camera_fails_cleanly_with_default_k(tmp_path):
    pytest.importorskip("pycolmap")
    seq = render_room(tmp_path, n_frames=24, static=True)
    rows, w, h = read_frames(seq.root, seq.dataset, seq.video_id)
    params = IntrinsicsParams(n_frames=24, min_frames=20, min_registered=10)
    r = estimate_video(IntrinsicsTask(seq.video_id, seq.root, seq.dataset, rows, w, h, DEFAULT_K, params))
    assert (r["status"], r["k_source"], r["fx"], r["k1"]) == ("no_parallax", "default", 400.0, None)
    # with the motion filter off, COLMAP itself must fail, and say why
    r = estimate_video(IntrinsicsTask(seq.video_id, seq.root, seq.dataset, rows, w, h, None,
                                      replace(params, min_motion=0.0, max_attempts=1)))
    assert r["status"] in ("no_initial_pair", "too_few_registered", "no_matches"), r["error"]
    assert r["k_source"] is None and r["fx"] is None and r["attempts"][0]["status"] == r["status"]
    folder = out_dir(seq.root, seq.dataset, seq.video_id)
    assert read_result(seq.root, seq.dataset, seq.video_id)["status"] == r["status"]
    assert not (folder / WORKSPACE).exists() and not list(folder.glob(f"{TMP_MARK}*"))  # workspace cleaned up


@pytest.mark.parametrize("executor", ["local", "ray"])
def test_the_curate_pipeline_fills_k_from_colmap(room, tmp_path, executor):
    """The real pipeline: MP4 -> `kbr curate all --colmap` -> K in videos.parquet and frames.parquet.

    With ``--executor ray`` the COLMAP task asks for 4 CPUs, cut down to the local instance's 2.
    """
    import av
    import numpy as np
    import pyarrow.parquet as pq
    from PIL import Image
    from typer.testing import CliRunner

    from kbr.curate.cli import app
    from tests.helpers import write_manifest

    clip = tmp_path / "room.mp4"
    with av.open(str(clip), "w") as out:  # the rendered room as a 10-FPS H.264 video
        stream = out.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = 640, 360, "yuv420p"
        stream.options = {"crf": "12", "preset": "veryfast"}
        for _, _, rel in room.rows:
            img = np.asarray(Image.open(room.root / rel).convert("RGB"))
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    manifest = write_manifest(tmp_path / "rooms.csv", [{"video_id": "room", "path": str(clip), "category": "indoor"}])
    args = ["all", str(manifest), "--root", str(tmp_path / "d"), "--trim-s", "0", "--keep", "60", "--every", "60",
            "--colmap", "--colmap-frames", "60"]
    if executor == "ray":
        pytest.importorskip("ray")
        res = subprocess.run([sys.executable, "-m", "kbr.curate", *args, "--executor", "ray", "--ray-cpus", "2"],
                             cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True, timeout=900)
        assert res.returncode == 0, res.stderr[-3000:]
        assert "warning: intrinsics: asked for" in res.stderr  # 4 CPUs requested, the largest node has 2
    else:
        res = CliRunner().invoke(app, args, catch_exceptions=False)
        assert res.exit_code == 0, res.output
    video = pq.read_table(tmp_path / "d" / "rooms" / "index" / "videos.parquet").to_pylist()[0]
    assert (video["k_source"], video["k_status"]) == ("colmap", "ok"), video["k_error"]
    assert video["fx"] == pytest.approx(500.0, rel=0.03) and video["fy"] == pytest.approx(500.0, rel=0.03)
    assert abs(video["cx"] - 320.0) < 0.03 * 640 and abs(video["cy"] - 180.0) < 0.03 * 360
    assert video["camera_model"] in IntrinsicsParams().models and video["k_registered"] >= 30
    frames = pq.read_table(tmp_path / "d" / "rooms" / "index" / "frames.parquet").to_pylist()
    assert len(frames) == 60 and {(f["fx"], f["cy"], f["k1"]) for f in frames} == {
        (video["fx"], video["cy"], video["k1"])}
