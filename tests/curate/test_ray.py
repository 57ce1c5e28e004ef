"""--executor ray on a local Ray instance (2 CPUs): the same index as the local executor, worker deaths
retried or reported, a killed driver resumed, and the shared download budget held across Ray workers.

Ray runs in a child process (`python -m kbr.curate ... --executor ray`), the way a user runs it; the local
reference runs in this process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from kbr.eval.synth.clips import Shot, render_tour
from tests.helpers import (
    FAST,
    REPO,
    cmdline,
    curate,
    holders,
    kill_worker,
    max_in_window,
    same_index,
    tables,
    url_rows,
    write_manifest,
)

pytest.importorskip("ray")

RAY = ["--executor", "ray", "--ray-cpus", "2"]


def ray_curate(*args, check: bool = True) -> subprocess.CompletedProcess:
    res = subprocess.run([sys.executable, "-m", "kbr.curate", *map(str, args)], cwd=REPO, capture_output=True,
                         text=True, timeout=600)
    assert not check or res.returncode in (0, 1), res.stderr[-3000:]
    return res


def test_ray_index_equals_local_index(tmp_path, server, videos):
    manifest = write_manifest(tmp_path / "rt.csv", url_rows(server, {
        "a": "v25.mp4", "b": "v30.mp4", "gone": "nope.mp4", "garbage": "garbage.mp4"}))
    local = curate("all", manifest, "--root", tmp_path / "local", *FAST)
    assert local.exit_code == 1, local.output
    res = ray_curate("all", manifest, "--root", tmp_path / "ray", *FAST, *RAY)
    assert res.returncode == 1
    same_index(tmp_path / "local", tmp_path / "ray", "rt")
    vt, ft = tables(tmp_path / "ray", "rt")
    assert vt.column("status").to_pylist() == ["ok", "ok", "not_found", "corrupt"] and ft.num_rows > 0
    config = json.loads((tmp_path / "ray" / "rt" / "index" / "config.json").read_text())
    assert config["executor"] == "ray" and config["ray"]["num_cpus"] == 2
    assert not list((tmp_path / "ray").rglob(".tmp-*"))


@pytest.fixture()
def cluster(tmp_path):
    """A one-node Ray cluster started the way the README says (`ray start --head`); yields its address."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    ray_bin = Path(sys.executable).with_name("ray")
    head = subprocess.Popen([str(ray_bin), "start", "--head", "--block", "--port", str(port), "--num-cpus", "2",
                             "--include-dashboard=false", "--disable-usage-stats"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.2)
        yield f"127.0.0.1:{port}"
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()
        record = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"  # `ray start` leaves it behind
        if record.is_file() and record.read_text().strip().endswith(f":{port}"):
            record.unlink()


def test_existing_cluster_via_ray_address(tmp_path, server, videos, cluster):
    manifest = write_manifest(tmp_path / "cl.csv", url_rows(server, {"a": "v25.mp4", "b": "v30.mp4"}))
    assert curate("all", manifest, "--root", tmp_path / "local", *FAST).exit_code == 0
    res = ray_curate("all", manifest, "--root", tmp_path / "ray", *FAST, "--executor", "ray", "--ray-address", cluster)
    assert res.returncode == 0, res.stderr[-3000:]
    same_index(tmp_path / "local", tmp_path / "ray", "cl")
    server.requests.clear()  # the first driver left the cluster up; a second one finds everything done
    res = ray_curate("all", manifest, "--root", tmp_path / "ray", *FAST, "--executor", "ray", "--ray-address", cluster)
    assert res.returncode == 0 and server.requests == [], res.stderr[-3000:]
    same_index(tmp_path / "local", tmp_path / "ray", "cl")


def test_ray_cribstv_index_equals_local_index(tmp_path):
    tour, _ = render_tour(tmp_path / "tour.mp4", [Shot("pan", 60), Shot("static", 45), Shot("pan", 50)], seed=5)
    manifest = write_manifest(tmp_path / "cribstv_rt.csv", [
        {"video_id": "t", "path": str(tour.path), "category": "indoor", "subcategory": "house"}])
    assert curate("all", manifest, "--root", tmp_path / "local").exit_code == 0
    assert ray_curate("all", manifest, "--root", tmp_path / "ray", *RAY).returncode == 0
    same_index(tmp_path / "local", tmp_path / "ray", "cribstv_rt", ("videos", "frames", "scenes"))


def test_killed_worker_is_retried_or_reported(tmp_path, long_videos):
    base = ["all", long_videos, "--trim-s", "1", "--retries", "0"]
    assert curate(*base, "--root", tmp_path / "local").exit_code == 0
    root = tmp_path / "ray"
    video, frames = root / "k" / "videos" / "l1.mp4", root / "k" / "frames" / ".tmp-l1"  # staging
    cmd = [sys.executable, "-m", "kbr.curate", *map(str, base), "--root", str(root), *RAY]

    # no retries left: the lost worker is a status row and the other video still completes
    proc = subprocess.Popen([*cmd, "--worker-retries", "0"], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    kill_worker(proc, video, frames)
    assert proc.wait(timeout=300) == 1, proc.stderr.read()[-3000:]
    vt, ft = tables(root, "k")
    rows = {r["video_id"]: r for r in vt.to_pylist()}
    assert rows["l1"]["status"] == "worker_lost" and "Worker" in rows["l1"]["error"], rows["l1"]
    assert rows["l2"]["status"] == "ok" and set(ft.column("video_id").to_pylist()) == {"l2"}

    # with retries: the next run redoes l1, its worker is killed again, and the retry finishes the video
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    killed = kill_worker(proc, video, frames)
    assert proc.wait(timeout=300) == 0, proc.stderr.read()[-3000:]
    assert not Path(f"/proc/{killed}").exists()
    same_index(tmp_path / "local", root, "k")
    for rel in tables(root, "k")[1].column("path").to_pylist():
        assert (root / rel).read_bytes() == (tmp_path / "local" / rel).read_bytes()
    assert not list(root.rglob(".tmp-*"))


def test_killed_driver_resumes_to_the_same_index(tmp_path, long_videos):
    base = ["all", long_videos, "--trim-s", "1", "--retries", "0"]
    assert curate(*base, "--root", tmp_path / "local").exit_code == 0
    root = tmp_path / "ray"
    video, frames = root / "k" / "videos" / "l1.mp4", root / "k" / "frames" / ".tmp-l1"  # staging
    proc = subprocess.Popen([sys.executable, "-m", "kbr.curate", *map(str, base), "--root", str(root), *RAY], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while len(list(frames.rglob("*.jpg"))) < 20 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    workers = [p for p in holders(video) if p != proc.pid]
    os.kill(proc.pid, signal.SIGKILL)  # the driver only: Ray must stop its tasks by itself
    proc.wait()
    assert workers, "the video finished before the driver could be killed"
    deadline = time.time() + 60
    while any(Path(f"/proc/{p}").exists() and "ray::" in cmdline(p) for p in workers) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(Path(f"/proc/{p}").exists() and "ray::" in cmdline(p) for p in workers), "orphan workers"
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # what is left of the dead driver's local Ray instance
    except ProcessLookupError:
        pass
    res = ray_curate(*base, "--root", root, *RAY)
    assert res.returncode == 0, res.stderr[-3000:]
    same_index(tmp_path / "local", root, "k")
    assert not list(root.rglob(".tmp-*"))


def test_the_ray_driver_alone_holds_the_run_lock(tmp_path, long_videos):
    """While Ray workers extract frames the driver holds ``.lock`` (no worker has it open); a second run exits 2
    naming the driver, and the lock is free as soon as the driver ends (the local Ray instance kept nothing)."""
    root = tmp_path / "d"
    base = ["all", long_videos, "--root", root, "--trim-s", "1", "--retries", "0"]
    lock, frames = root / "k" / ".lock", root / "k" / "frames"
    log = open(tmp_path / "driver.log", "w")  # a file, not a pipe: nobody reads while the second run runs
    driver = subprocess.Popen([sys.executable, "-m", "kbr.curate", *map(str, base), *RAY], cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=log)
    log.close()
    while driver.poll() is None and not list(frames.rglob("*.jpg")):
        time.sleep(0.01)
    assert driver.poll() is None, "the Ray run ended before the second one started"
    assert holders(lock) == [driver.pid]
    res = curate(*base)
    assert res.exit_code == 2, res.output
    errors = [line for line in res.output.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith(f"error: another kbr curate run (pid {driver.pid}, started ")
    assert driver.wait(timeout=300) == 0, (tmp_path / "driver.log").read_text()[-3000:]
    assert curate(*base).exit_code == 0  # free at once: nothing of the Ray instance inherited it
    assert json.loads(lock.read_text())["pid"] == os.getpid()

def test_ray_workers_share_one_download_budget(tmp_path, server, videos):
    """8 download tasks at once (0.25 CPU each on 2 CPUs), a budget of 2 starts per second."""
    names = {f"c{i}": ("v25.mp4", "v30.mp4")[i % 2] for i in range(5)}
    manifest = write_manifest(tmp_path / "rl.csv", url_rows(server, names))
    res = ray_curate("download", manifest, "--root", tmp_path / "d", "--retries", "0", "--videos-per-hour", "7200",
                     "--max-concurrent-downloads", "0", "--ray-resources", "download:cpus=0.25", *RAY)
    assert res.returncode == 0, res.stderr[-3000:]  # every download succeeded (frames not extracted yet)
    report = json.loads((tmp_path / "d" / "rl" / "report" / "downloads.json").read_text())
    assert report["executor"] == "ray" and report["n_starts"] == 5
    for window in (0.5, 1.0, 2.0):
        assert max_in_window(report["starts_s"], window) <= 1 + 2 * window + 1e-6
    assert report["starts_s"][-1] >= 2.0 - 1e-3
    assert sorted(p for p in server.requests if p.endswith(".mp4")).count("/v25.mp4") >= 3


def test_bad_executor_options_exit_2(tmp_path, videos):
    manifest = write_manifest(tmp_path / "x.csv", [{"video_id": "a", "path": str(videos["v25"].path),
                                                     "category": "natural"}])
    res = curate("all", manifest, "--root", tmp_path / "d", "--executor", "spark")
    assert res.exit_code == 2 and "--executor 'spark': choose local or ray" in res.output
    res = curate("all", manifest, "--root", tmp_path / "d", "--ray-resources", "frames:cpus=two")
    assert res.exit_code == 2 and "'two' is not a number" in res.output
    res = curate("all", manifest, "--root", tmp_path / "d", "--executor", "ray", "--ray-address", "127.0.0.1:1")
    assert res.exit_code == 2 and "cannot start or reach Ray" in res.output


def test_a_killed_limiter_actor_keeps_every_row(tmp_path, server, videos):
    """The download limiter's actor killed mid-run: Ray restarts it, and the calls it was serving are retried on
    the new one, so no worker ends in a traceback and every row is in the index (an empty budget: downloads go on)."""
    manifest = write_manifest(tmp_path / "rk.csv", url_rows(server, {f"k{i}": "v25.mp4" for i in range(4)}))
    root = tmp_path / "d"
    cmd = [sys.executable, "-m", "kbr.curate", "download", str(manifest), "--root", str(root), "--retries", "0",
           "--max-concurrent-downloads", "1", "--limit-rate", "40K", *RAY]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline, killed = time.time() + 180, None
        while killed is None and time.time() < deadline and proc.poll() is None:
            if list((root / "rk" / "videos").glob(".tmp-*")):  # a download holds the one slot, the others wait
                for pid in (int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()):
                    if "DownloadLimiter" in cmdline(pid):
                        os.kill(pid, signal.SIGKILL)
                        killed = pid
                        break
            time.sleep(0.05)
        assert killed is not None, "no limiter actor found while a download ran"
        _, err = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "Traceback" not in err and "RayActorError" not in err, err[-3000:]
    rows = {r["video_id"]: r for r in tables(root, "rk")[0].to_pylist()}
    assert sorted(rows) == [f"k{i}" for i in range(4)], rows
    assert all(r["status"] == "not_extracted" for r in rows.values()), rows  # every download went through
    assert proc.returncode == 0, err[-3000:]


def test_a_limiter_actor_that_stays_dead_is_limiter_gone():
    """No actor to retry on (it cannot restart): the call raises LimiterGone, the one error the download stage turns
    into a ``download_error`` line, not Ray's RayActorError."""
    code = """if True:
    import time
    import ray
    from kbr.curate.download.limiter import DownloadLimiter, LimiterGone, Limits
    from kbr.curate.ray_executor import RayLimiter
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False, logging_level="error")
    actor = ray.remote(DownloadLimiter).options(num_cpus=0, max_restarts=0).remote(Limits())
    lim = RayLimiter(actor)
    assert lim.try_acquire("a") == 0
    ray.kill(actor)  # (asynchronous: a call or two may still reach the actor)
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            lim.try_acquire("b")
        except LimiterGone as e:
            print("gone:", e)
            break
        time.sleep(0.1)
    ray.shutdown()
    """
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "gone: the run's download limiter stopped (" in res.stdout, res.stderr[-3000:]


def test_ray_workers_log_ffmpeg_messages(tmp_path):
    """A Ray worker is not the run's child, so it does not inherit the run's descriptor 2: each task points its own
    at report/curate.log, and FFmpeg's messages on a clip with a damaged stretch (still ``ok``) are logged there
    and kept off the terminal, as under the local executor."""
    from kbr.eval.synth.clips import damage, render_video

    src = render_video(tmp_path / "src.mp4", fps=25, duration_s=8, gop=50, size=(320, 180)).path
    bad = damage(src, tmp_path / "dm.mp4", at=0.3, n_bytes=300)
    manifest = write_manifest(tmp_path / "slowtv_dm.csv", [{"video_id": "dm", "path": str(bad),
                                                           "category": "natural"}])
    res = ray_curate("all", manifest, "--root", tmp_path / "d", "--trim-s", "0", "--keep", "10", "--every", "20",
                     "--split-gap", "1", *RAY)
    assert res.returncode == 0 and "dm: ok" in res.stderr, res.stderr[-3000:]
    assert "[h264 @ 0x" not in res.stdout + res.stderr
    log = tmp_path / "d" / "slowtv_dm" / "report" / "curate.log"
    assert "[h264 @ 0x" in (log.read_text() if log.exists() else ""), "FFmpeg's messages were not logged"
