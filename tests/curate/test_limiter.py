"""The shared download limiter: budget per window, concurrent slots, lost leases, global pauses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from kbr.curate.download.limiter import DownloadLimiter, Limits, slot
from tests.helpers import REPO, curate, holders, max_in_window, tables, url_rows, write_manifest


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def simulate(limiter: DownloadLimiter, clock: Clock, workers: int, duration_s: float, hold_s: float) -> list[float]:
    """`workers` workers that each ask, sleep as told, hold a slot for `hold_s`, release, and ask again."""
    next_ask = dict.fromkeys(range(workers), clock.t)
    holding: dict[int, tuple[str, float]] = {}
    n = 0
    while clock.t < 1000.0 + duration_s:
        clock.t = min([*next_ask.values(), *(end for _, end in holding.values())])
        for w, (holder, end) in list(holding.items()):
            if end <= clock.t:
                limiter.release(holder)
                del holding[w]
                next_ask[w] = clock.t
        for w, at in list(next_ask.items()):
            if at <= clock.t:
                n += 1
                wait = limiter.try_acquire(f"w{w}-{n}")
                if wait == 0:
                    holding[w] = (f"w{w}-{n}", clock.t + hold_s)
                    del next_ask[w]
                else:
                    next_ask[w] = clock.t + wait
    return limiter.stats()["starts"]


@pytest.mark.parametrize("workers", [1, 4, 16])
def test_budget_per_minute_holds_for_any_number_of_workers(workers):
    clock = Clock()
    limiter = DownloadLimiter(Limits(videos_per_hour=10 * 60, burst=1, concurrent=0), clock)  # 10 per minute
    starts = simulate(limiter, clock, workers, duration_s=600, hold_s=2.0)
    assert max_in_window(starts, 60.0) <= 10
    assert len(starts) >= 99  # and the budget is used, not starved: 10/min over 10 min
    if workers == 1:
        assert len(starts) <= 101


def test_burst_and_concurrency():
    clock = Clock()
    limiter = DownloadLimiter(Limits(videos_per_hour=60, burst=3, concurrent=2), clock)
    starts = simulate(limiter, clock, workers=8, duration_s=3600, hold_s=5.0)
    # any window of T seconds: at most burst + rate * T starts
    for window in (1.0, 60.0, 600.0):
        assert max_in_window(starts, window) <= 3 + window / 60
    assert max_in_window(starts, 5.0) <= 2  # two slots, each held 5 s


def test_a_lost_holder_gives_its_slot_back_after_the_lease():
    clock = Clock()
    limiter = DownloadLimiter(Limits(concurrent=1, lease_s=60), clock)
    assert limiter.try_acquire("killed") == 0.0
    assert limiter.try_acquire("other") > 0
    clock.t += 30
    assert limiter.renew("killed")  # a live holder keeps its slot by renewing
    clock.t += 59
    assert limiter.try_acquire("other") > 0
    clock.t += 2  # no renewal for 61 s: the holder is presumed dead
    assert not limiter.renew("killed")
    assert limiter.try_acquire("other") == 0.0


def test_pause_stops_every_worker():
    clock = Clock()
    limiter = DownloadLimiter(Limits(concurrent=0), clock)
    limiter.pause(600)
    assert limiter.try_acquire("a") == pytest.approx(600)
    limiter.pause(10)  # never shortens a running pause
    clock.t += 599
    assert limiter.try_acquire("a") == pytest.approx(1)
    clock.t += 1
    assert limiter.try_acquire("a") == 0.0


def test_bad_limits_are_refused():
    for bad in ({"videos_per_hour": -1}, {"burst": 0}, {"concurrent": -1}, {"lease_s": 0}):
        with pytest.raises(ValueError):
            Limits(**bad)


def test_slot_with_threads_never_exceeds_concurrency():
    limiter = DownloadLimiter(Limits(concurrent=2))
    live, peak, lock = [0], [0], threading.Lock()

    def work(i: int) -> None:
        with slot(limiter, f"t{i}", max_sleep_s=0.01):
            with lock:
                live[0] += 1
                peak[0] = max(peak[0], live[0])
            time.sleep(0.05)
            with lock:
                live[0] -= 1

    threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert peak[0] == 2 and limiter.stats()["holding"] == 0 and len(limiter.stats()["starts"]) == 6


def test_process_pool_downloads_share_one_budget(tmp_path, server, videos):
    """--jobs 3 with 4 videos, a budget of 2 starts per second: the starts the shared limiter granted obey it."""
    names = {f"c{i}": name for i, name in enumerate(["v25.mp4", "v30.mp4", "v25.mp4", "v30.mp4"])}
    manifest = write_manifest(tmp_path / "lim.csv", url_rows(server, names))
    res = curate("download", manifest, "--root", tmp_path / "d", "--jobs", "3", "--videos-per-hour", "7200",
                 "--max-concurrent-downloads", "0", "--retries", "0")
    assert res.exit_code == 0, res.output  # every download succeeded (frames not extracted yet)
    vt, _ = tables(tmp_path / "d", "lim")
    assert vt.column("status").to_pylist() == ["not_extracted"] * 4
    report = json.loads((tmp_path / "d" / "lim" / "report" / "downloads.json").read_text())
    assert report["n_starts"] == 4 and report["limits"]["videos_per_hour"] == 7200
    starts = report["starts_s"]
    for window in (0.5, 1.0, 1.5):
        assert max_in_window(starts, window) <= 1 + 2 * window + 1e-6
    assert starts[-1] >= 1.5 - 1e-3  # 4 starts at 2/s with a burst of 1 take at least 1.5 s


def test_a_rate_limit_pauses_every_later_download(tmp_path, server, videos):
    """HTTP 429 on the first row: the next row's download does not start before the long backoff is over."""
    rows = url_rows(server, {"busy": "status/429/busy.mp4", "ok": "v25.mp4"})
    manifest = write_manifest(tmp_path / "rl.csv", rows)
    res = curate("download", manifest, "--root", tmp_path / "d", "--retries", "0", "--long-backoff-s", "2")
    assert res.exit_code == 1, res.output
    vt, _ = tables(tmp_path / "d", "rl")
    assert vt.column("status").to_pylist() == ["rate_limited", "not_extracted"]
    starts = json.loads((tmp_path / "d" / "rl" / "report" / "downloads.json").read_text())["starts_s"]
    assert len(starts) == 2 and starts[1] >= 2.0  # the pause the 429 set, though this row never saw a 429


def _children(pid: int) -> list[int]:
    kids = []
    for p in filter(str.isdigit, os.listdir("/proc")):
        try:
            if Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[1] == str(pid):
                kids.append(int(p))
        except OSError:
            continue
    return kids


def test_a_killed_limiter_helper_keeps_every_row(tmp_path, server, videos):
    """--jobs 2: the limiter's helper process killed mid-run: the download under way finishes, the videos still
    waiting for a slot are one ``download_error`` line each (retried by the next run), and the index is written."""
    manifest = write_manifest(tmp_path / "lk.csv", url_rows(server, {"a": "v25.mp4", "b": "v30.mp4", "c": "v25.mp4"}))
    root = tmp_path / "d"
    cmd = [sys.executable, "-m", "kbr.curate", "download", str(manifest), "--root", str(root), "--jobs", "2",
           "--retries", "0", "--max-concurrent-downloads", "1", "--limit-rate", "20K"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline, lock, helper = time.time() + 120, root / "lk" / ".lock", None
    while helper is None and time.time() < deadline and proc.poll() is None:
        if list((root / "lk" / "videos").glob(".tmp-*")):  # a download holds the one slot, the others wait
            helpers = [p for p in _children(proc.pid) if p not in holders(lock)]  # the helper drops the lock
            if helpers:
                helper = helpers[0]
                os.kill(helper, signal.SIGKILL)
        time.sleep(0.02)
    assert helper is not None, "no limiter helper found"
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1 and "Traceback" not in err, err[-3000:]
    rows = {r["video_id"]: r for r in tables(root, "lk")[0].to_pylist()}
    assert sorted(rows) == ["a", "b", "c"], rows
    lost = [v for v, r in rows.items() if r["status"] == "download_error"]
    assert lost and all("download limiter stopped" in rows[v]["error"] for v in lost), rows
    assert any(r["status"] == "not_extracted" for r in rows.values()), rows  # the download under way finished
    assert sum("download limiter stopped" in line for line in err.splitlines()) == len(lost), err
    assert curate("download", manifest, "--root", root, "--retries", "0").exit_code == 0  # the next run gets them
