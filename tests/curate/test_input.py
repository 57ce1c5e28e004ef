"""Careless and hostile input: one ``error:`` line and exit 2 before any work, never a traceback; cookies
stay private; ``%`` in the root is literal; a download-only run's exit status is its downloads'.

Every test runs the real CLI (`tests.helpers.curate`); downloads are the real yt-dlp on loopback.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile

import pytest

from kbr.curate.download.fetch import private_cookies
from tests.helpers import COOKIE, CookieServer, curate, tables, url_rows, write_cookies, write_manifest

ROW = {"video_id": "a", "url": "https://example.com/a.mp4", "category": "natural"}


def refused(res, *expected: str) -> str:
    """`res` exited 2 with exactly one line, ``error: ...`` holding every `expected` text, and no traceback."""
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


@pytest.fixture()
def local(tmp_path, videos):
    """A manifest with one local video (no network), and the root a run would write."""
    row = {"video_id": "a", "path": str(videos["v25"].path), "category": "natural"}
    return write_manifest(tmp_path / "loc.csv", [row]), tmp_path / "root"


def test_manifest_not_utf8_names_the_line(tmp_path):
    m = tmp_path / "latin.csv"
    m.write_bytes(b"video_id,url,category\nabc,https://e.com/abc,natural\nabd,https://e.com/abd,caf\xe9\n")
    refused(curate("all", m, "--root", tmp_path / "root"), "latin.csv:3: not UTF-8", "save the manifest as UTF-8")
    assert not (tmp_path / "root").exists()


@pytest.mark.parametrize("option, value", [("--trim-s", "inf"), ("--trim-start-s", "nan"), ("--trim-end-s", "-1"),
                                           ("--trim-s", "-inf")])
def test_bad_trim_options(local, option, value):
    manifest, root = local
    refused(curate("frames", manifest, "--root", root, option, value), f"{option} ",
            "must be a finite number of seconds >= 0")
    assert not root.exists()


@pytest.mark.parametrize("value", ["inf", "nan", "-3", "-inf"])
def test_bad_trim_in_a_row(tmp_path, value):
    m = write_manifest(tmp_path / "t.csv", [{**ROW, "trim_start_s": value}])
    refused(curate("all", m, "--root", tmp_path / "root"), f"t.csv:2: trim_start_s '{value}' must be >= 0 and finite")


def test_inf_in_any_number_option(local):
    manifest, root = local
    refused(curate("download", manifest, "--root", root, "--backoff-s", "inf"), "--backoff-s inf: must be a finite")


@pytest.mark.parametrize("rate", ["4Q", "0", "4MB", "fast"])
def test_bad_limit_rate_is_refused_before_any_download(tmp_path, server, rate):
    m = write_manifest(tmp_path / "lr.csv", url_rows(server, {"x1": "v25.mp4", "x2": "v30.mp4"}))
    refused(curate("download", m, "--root", tmp_path / "root", "--limit-rate", rate),
            f"--limit-rate {rate!r}: expected bytes per second")
    assert server.requests == [] and not (tmp_path / "root").exists()


def test_root_that_is_a_file(local):
    manifest, root = local
    root.write_text("not a folder")
    refused(curate("all", manifest, "--root", root), f"--root {root}: is a file, not a folder")
    assert root.read_text() == "not a folder"


def test_root_below_a_file_cannot_be_written(local):
    manifest, root = local
    root.write_text("not a folder")
    refused(curate("all", manifest, "--root", root / "sub"), f"--root {root / 'sub'}: cannot write there")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_root_cannot_be_written(local):
    manifest, root = local
    (root / "loc").mkdir(parents=True)
    (root / "loc").chmod(0o555)
    try:
        refused(curate("all", manifest, "--root", root), f"--root {root}: cannot write there")
    finally:
        (root / "loc").chmod(0o755)


@pytest.mark.parametrize("name", ["..csv", ".csv", "my data.csv", "a\\b.csv", "x" * 65 + ".csv"])
def test_manifest_name_must_be_a_safe_dataset_name(tmp_path, name):
    m = write_manifest(tmp_path / name, [ROW])
    refused(curate("all", m, "--root", tmp_path / "root"), "is not a safe dataset name", "rename the file")
    refused(curate("validate", m), "is not a safe dataset name")
    assert not (tmp_path / "root").exists()


def test_path_that_is_a_directory(tmp_path):
    (tmp_path / "clips").mkdir()
    m = write_manifest(tmp_path / "dirs.csv", [{"video_id": "a", "path": "clips", "category": "natural"}])
    refused(curate("all", m, "--root", tmp_path / "root"), "dirs.csv:2: path 'clips' is a directory")


def test_ids_that_differ_only_in_case(tmp_path):
    m = write_manifest(tmp_path / "case.csv", [ROW, {**ROW, "video_id": "b"}, {**ROW, "video_id": "A"}])
    refused(curate("validate", m), "case.csv:4: video_id 'A' differs from 'a' (line 2) only in case",
            "case-insensitive file systems")


@pytest.mark.parametrize("url", [
    "http://169.254.169.254/latest/meta-data/iam/security-credentials/",  # AWS, GCP, Azure metadata
    "http://169.254.170.2/v2/credentials",  # ECS task credentials
    "http://[fe80::1]/v.mp4",
    "http://[fe80::a:b%25eth0]:8080/v.mp4",
    "https://[febf::1]/v.mp4",  # the top of fe80::/10
    "http://2852039166/v.mp4",  # 169.254.169.254 as one number: resolvers take it
    "http://0xa9.0xfe.0xa9.0xfe/v.mp4",
    "http://[::ffff:169.254.169.254]/v.mp4",
])
def test_link_local_urls_are_refused(tmp_path, url):
    m = write_manifest(tmp_path / "meta.csv", [{**ROW, "url": url}])
    refused(curate("all", m, "--root", tmp_path / "root"), "meta.csv:2: url", "link-local address")
    assert not (tmp_path / "root").exists()


def test_percent_in_root_is_literal(tmp_path, server):
    """yt-dlp's output template must not expand the root: ``%(id)s`` and ``%%`` stay as written."""
    root = tmp_path / "r%(id)s%%x"
    m = write_manifest(tmp_path / "pct.csv", url_rows(server, {"p": "v25.mp4"}))
    res = curate("download", m, "--root", root, "--retries", "0")
    assert res.exit_code == 0, res.output
    videos = root / "pct" / "videos"
    assert (videos / "p.mp4").is_file() and (videos / "p.info.json").is_file()
    written = {p.relative_to(tmp_path).parts[0] for p in tmp_path.rglob("*") if p.is_file()}
    assert written == {"pct.csv", root.name}, written  # nothing left beside the root under an expanded name


def test_download_only_run_exits_0_when_every_download_succeeded(tmp_path, server):
    m = write_manifest(tmp_path / "dl.csv", url_rows(server, {"d1": "v25.mp4", "d2": "v30.mp4"}))
    res = curate("download", m, "--root", tmp_path / "root", "--retries", "0")
    assert res.exit_code == 0, res.output
    assert "downloads: 2/2 ok" in res.output
    vt, _ = tables(tmp_path / "root", "dl")
    assert vt.column("status").to_pylist() == ["not_extracted"] * 2  # the index still says what is missing

    m = write_manifest(tmp_path / "dl.csv", url_rows(server, {"d1": "v25.mp4", "gone": "nope.mp4"}))
    res = curate("download", m, "--root", tmp_path / "root", "--retries", "0")
    assert res.exit_code == 1 and "downloads: 1/2 ok" in res.output, res.output


@pytest.fixture()
def cookie_server(videos):
    srv = CookieServer(next(iter(videos.values())).path.parent)
    yield srv
    srv.close()


def _keys(obj) -> set[str]:
    if isinstance(obj, dict):
        return set(obj) | {k for v in obj.values() for k in _keys(v)}
    if isinstance(obj, list):
        return {k for v in obj for k in _keys(v)}
    return set()


def _private_copies() -> set[str]:
    return {n for n in os.listdir(tempfile.gettempdir()) if n.startswith("kbr-cookies-")}


def test_cookies_file_is_untouched_and_never_written_under_the_root(tmp_path, cookie_server):
    """Two workers download with the user's cookies; the server sets another cookie, so yt-dlp's jar changes."""
    cookies = write_cookies(tmp_path / "cookies.txt")
    before, mtime = cookies.read_bytes(), cookies.stat().st_mtime_ns
    copies = _private_copies()
    m = write_manifest(tmp_path / "ck.csv", url_rows(cookie_server, {"k1": "v25.mp4", "k2": "v30.mp4"}))
    root = tmp_path / "root"
    res = curate("download", m, "--root", root, "--cookies", cookies, "--jobs", "2", "--retries", "0")
    assert res.exit_code == 0, res.output  # the server answers 403 to a request without the cookie
    assert cookies.read_bytes() == before and cookies.stat().st_mtime_ns == mtime
    value = COOKIE[1].encode()
    leaks = [p for p in root.rglob("*") if p.is_file() and value in p.read_bytes()]
    assert not leaks, leaks
    for vid in ("k1", "k2"):
        info = json.loads((root / "ck" / "videos" / f"{vid}.info.json").read_text())
        assert info["formats"] and not _keys(info) & {"cookies", "http_headers"}
    assert _private_copies() == copies  # every worker's copy is gone


def test_private_cookies_copy_is_0600_and_deleted_even_on_failure(tmp_path):
    cookies = write_cookies(tmp_path / "cookies.txt")
    cookies.chmod(0o644)
    with pytest.raises(RuntimeError), private_cookies(str(cookies)) as copy:
        assert stat.S_IMODE(os.stat(copy).st_mode) == 0o600
        assert open(copy, "rb").read() == cookies.read_bytes() and copy != str(cookies)
        raise RuntimeError("the download failed")
    assert not os.path.exists(copy)


def test_a_row_the_csv_module_cannot_read_is_one_line(tmp_path):
    m = tmp_path / "big.csv"
    m.write_text("video_id,url,category\nabc,https://e.com/abc,natural\nabd,https://e.com/" + "x" * 140_000
                 + ",natural\n")
    refused(curate("validate", m), "big.csv:3: not a readable CSV row", "field larger than field limit")


def test_a_quoted_field_over_two_lines_keeps_later_line_numbers(tmp_path):
    m = tmp_path / "multi.csv"
    m.write_text('video_id,url,category,subcategory\nabc,https://e.com/abc,natural,"two\nlines"\n'
                 "bad id,https://e.com/x,natural,\n")
    refused(curate("validate", m), "multi.csv:4: video_id 'bad id' is not a safe file name")


def test_rejects_file_not_utf8_names_the_line(tmp_path):
    from kbr.curate.manifest import ManifestError
    from kbr.curate.shots.decide import read_rejects

    p = tmp_path / "r.csv"
    p.write_bytes(b"video_id,scene,reason\nabc,3,caf\xe9\n")
    with pytest.raises(ManifestError) as e:
        read_rejects(p)
    assert e.value.problems == [f"{p}:2: not UTF-8 text (byte 0xe9); save the rejects file as UTF-8"]


def test_proxy_password_never_reaches_config_json(tmp_path, monkeypatch):
    import json

    from kbr.curate.config import CurateConfig
    from kbr.curate.download.fetch import DownloadOptions

    proxy = "http://user:s3cret-pw@proxy.example:3128"
    monkeypatch.setattr("sys.argv", ["kbr", "curate", "all", "m.csv", "--proxy", proxy])
    d = CurateConfig(root=tmp_path, download=DownloadOptions(proxy=proxy)).to_dict()
    text = json.dumps(d)
    assert "s3cret-pw" not in text
    assert d["download"]["proxy"] == "http://user:***@proxy.example:3128" and d["argv"][-1] == d["download"]["proxy"]


def test_a_host_name_that_resolves_link_local_is_refused_at_download(tmp_path, monkeypatch):
    # No DNS here: the resolver answers for the one name as a cloud's would (metadata.google.internal is
    # 169.254.169.254 on GCP); every other name goes to the real resolver. yt-dlp must never be reached.
    import socket

    real = socket.getaddrinfo

    def resolver(host, *args, **kw):
        if host == "metadata.google.internal":
            return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", ("169.254.169.254", 0))]
        return real(host, *args, **kw)

    monkeypatch.setattr(socket, "getaddrinfo", resolver)
    monkeypatch.setattr("yt_dlp.YoutubeDL.extract_info", lambda *a, **k: pytest.fail("yt-dlp was called"))
    m = write_manifest(tmp_path / "meta.csv", [{**ROW, "url": "http://metadata.google.internal/computeMetadata/v1/"}])
    res = curate("all", m, "--root", tmp_path / "root", "--retries", "0")
    assert res.exit_code == 1, res.output
    videos, _ = tables(tmp_path / "root", "meta")
    row = videos.to_pylist()[0]
    assert row["status"] == "link_local"
    assert "resolves to the link-local address 169.254.169.254" in row["error"]
