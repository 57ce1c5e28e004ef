"""Hostile input and secrets (issue 28): malformed URLs, disguised link-local hosts, control characters, passwords."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from tests.helpers import REPO, curate, write_manifest

ROW = {"video_id": "a", "category": "natural"}


def _errors(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.startswith("error: ")]


@pytest.mark.parametrize(("url", "why"), [
    ("http://[fe80::1/x", "is not a valid URL (Invalid IPv6 URL)"),
    ("http://[notanip]/", "is not a valid URL ("),
    ("http://host:99999/v.mp4", "is not a valid URL (Port out of range"),
    ("http://169.254.169.254./latest/meta-data", "link-local address"),
    ("http://169.254.169%2e254/latest", "link-local address"),
    ("http://%31%36%39.254.169.254/latest", "link-local address"),
    ("http://[::169.254.169.254]/latest", "link-local address"),
    ("http://[64:ff9b::169.254.169.254]/latest", "link-local address"),
    ("http://[64:ff9b::a9fe:a9fe]/latest", "link-local address"),
])
def test_malformed_and_disguised_urls_are_one_line_each(tmp_path, url, why):
    m = write_manifest(tmp_path / "u.csv", [{**ROW, "url": url}])
    res = curate("all", m, "--root", tmp_path / "root")
    assert res.exit_code == 2, res.output
    errors = _errors(res.output)
    assert len(errors) == 1 and errors[0].startswith("error: ") and "u.csv:2: url" in errors[0] and why in errors[0]
    assert "Traceback" not in res.output and not (tmp_path / "root").exists()


def test_an_id_whose_quoted_field_holds_a_line_break_is_refused(tmp_path):
    m = tmp_path / "nl.csv"
    m.write_text('video_id,url,category\n"ab\ncd",http://127.0.0.1:9/a.mp4,natural\nok,http://127.0.0.1:9/b.mp4,n\n')
    res = curate("validate", m)
    assert res.exit_code == 2
    assert _errors(res.output) == ["error: " + f"{m}:2: video_id 'ab\\ncd' holds a line break or control character"]


def test_a_nul_in_a_path_is_refused(tmp_path):
    m = write_manifest(tmp_path / "nul.csv", [{**ROW, "path": "clip\x00.mp4"}])
    res = curate("all", m, "--root", tmp_path / "root")
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert _errors(res.output) == [f"error: {m}:2: path 'clip\\x00.mp4' holds a line break or control character"]


def test_an_empty_root_is_refused(tmp_path, videos, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = write_manifest(tmp_path / "r.csv", [{**ROW, "path": str(videos["v25"].path)}])
    res = curate("all", m, "--root", "")
    assert res.exit_code == 2
    assert _errors(res.output) == ["error: --root '': give a folder (use --root . for the current one)"]
    assert not (tmp_path / "r").exists()


# -- secrets -------------------------------------------------------------------------------------------------


def test_a_password_in_a_url_is_stored_nowhere(tmp_path, server):
    url = server.url("v25.mp4").replace("http://", "http://kbr:pw-7c1e9d@")
    m = write_manifest(tmp_path / "pw.csv", [{**ROW, "url": url}, {**ROW, "video_id": "b",
                                                                    "url": url.replace("v25", "gone")}])
    root = tmp_path / "root"
    res = curate("all", m, "--root", root, "--trim-s", "2", "--keep", "10", "--every", "25", "--retries", "0")
    assert res.exit_code == 1, res.output  # b is a 404
    assert (root / "pw" / "videos" / "a.info.json").is_file()
    leaks = [p for p in root.rglob("*") if p.is_file() and b"pw-7c1e9d" in p.read_bytes()]
    assert not leaks, leaks
    import pyarrow.parquet as pq

    urls = pq.read_table(root / "pw" / "index" / "videos.parquet").column("url").to_pylist()
    assert urls == [url.replace("pw-7c1e9d", "***"), url.replace("pw-7c1e9d", "***").replace("v25", "gone")]


KILLED = """import os, signal, sys
from kbr.curate.download.fetch import private_cookies
with private_cookies(sys.argv[1]) as copy:
    print(copy, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
"""


def test_the_cookie_copy_of_a_killed_run_is_swept_by_the_next(tmp_path, videos):
    cookies = tmp_path / "cookies.txt"
    cookies.write_text("# Netscape HTTP Cookie File\n")
    proc = subprocess.run([sys.executable, "-c", KILLED, str(cookies)], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL
    left = Path(proc.stdout.strip())
    assert left.is_file() and left.name.startswith("kbr-cookies-")
    live = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    theirs = Path(tempfile.gettempdir()) / f"kbr-cookies-{live.pid}-x.txt"  # a live run's: left alone
    theirs.write_text("x")
    try:
        m = write_manifest(tmp_path / "ck.csv", [{**ROW, "path": str(videos["v25"].path)}])
        res = curate("download", m, "--root", tmp_path / "root", "--cookies", cookies)
        assert res.exit_code == 0, res.output
        assert not left.exists() and theirs.exists()
    finally:
        live.kill()
        live.wait()
        theirs.unlink(missing_ok=True)
    assert os.path.exists(cookies)


def test_the_cookie_sweep_leaves_a_file_that_only_shares_the_prefix(tmp_path):
    # house rule: nothing is deleted that the user did not ask to delete; only our own copies' names are swept
    from kbr.curate.download.cookies import sweep_cookie_copies

    mine = tmp_path / "kbr-cookies-mine.txt"  # the user's, say
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    ours = tmp_path / f"kbr-cookies-{dead.stdout.strip()}-abc.txt"  # a killed run's copy
    for p in (mine, ours):
        p.write_text("x")
    assert sweep_cookie_copies(str(tmp_path)) == 1
    assert mine.exists() and not ours.exists()
