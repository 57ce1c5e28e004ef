"""Download stage: fetch one manifest row with the yt-dlp Python API and return its record (never raise).

The record (``videos/<video_id>.json``) is the stage's commit marker: status, error text, attempts,
file name, checksum and the probed stream facts. A row whose record says ``ok`` and whose file still
matches its checksum is never fetched again; a permanent failure is not retried (unless asked); a
transient one is. Downloads go to ``videos/.tmp-<video_id>/`` (yt-dlp resumes its ``.part`` there) and
are moved into place only when complete and probed.

Secrets stay private: each yt-dlp run gets its own temporary copy of ``--cookies`` (yt-dlp rewrites the file
it is given), and the ``.info.json`` kept beside the video holds no cookies or request headers.
"""

from __future__ import annotations

import functools
import os
import random
import re
import shutil
import socket
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from urllib.parse import urlparse

from kbr.curate.download.cookies import private_cookies
from kbr.curate.download.guard import guarded
from kbr.curate.download.limiter import LimiterGone, Limits, slot
from kbr.curate.manifest import ManifestRow, link_local
from kbr.curate.status import (
    CORRUPT_UPSTREAM,
    IO_ERROR,
    LINK_LOCAL,
    LONG_BACKOFF,
    OK,
    StageResult,
    classify,
    is_permanent,
)
from kbr.curate.util import atomic_write_json, commit, disk_error, file_stamp, read_json, redact_url, sha256_file

# itag 136 is YouTube's 1280x720 H.264 video-only stream, the one the paper used; then any 720p H.264
# video-only stream; then the largest video-only stream up to 720p that is not AV1 (resolution matters
# more than codec, AV1 is slow to decode), then any up to 720p; then a combined stream; then anything
# (direct links, other sites). Video-only streams need no merging, hence no ffmpeg binary.
FORMAT = ("136/bv*[height=720][vcodec^=avc1]/bv*[height<=720][vcodec!^=av01]/bv*[height<=720]"
          "/b[height<=720]/bv*/b")


@dataclass(frozen=True)
class DownloadOptions:
    """yt-dlp pass-through and our retry policy (see ``kbr curate download --help``)."""

    format: str = FORMAT
    retries: int = 2  # extra attempts of ours, with backoff, for transient failures
    backoff_s: float = 10.0
    long_backoff_s: float = 600.0  # rate limits and bot checks: minutes, not seconds
    retry_failed: bool = False  # also retry permanent failures recorded by an earlier run
    sleep_interval: float | None = None
    max_sleep_interval: float | None = None
    limit_rate: str | None = None  # bytes/s, e.g. "4M"
    socket_timeout: float = 30.0
    cookies: str | None = None
    cookies_from_browser: str | None = None
    proxy: str | None = None
    extractor_args: tuple[str, ...] = field(default_factory=tuple)  # "youtube:player_client=web,android"
    limits: Limits = field(default_factory=Limits)  # the budget shared by every worker (`curate.download.limiter`)


@dataclass(frozen=True)
class DownloadTask:
    """One row to fetch. `limiter` is the run's shared `curate.download.limiter` object (None: no limit)."""

    row: ManifestRow
    videos_dir: Path
    options: DownloadOptions
    limiter: object | None = None

    @property
    def video_id(self) -> str:
        """The id of the row's video."""
        return self.row.video_id


def parse_extractor_args(items: tuple[str, ...]) -> dict[str, dict[str, list[str]]]:
    """yt-dlp's ``--extractor-args`` syntax, ``KEY:ARG=V1,V2;ARG2=V``, into its Python-API dict."""
    out: dict[str, dict[str, list[str]]] = {}
    for item in items:
        key, sep, rest = item.partition(":")
        if not sep or not key:
            raise ValueError(f"extractor args {item!r}: expected KEY:ARG=VALUE[,VALUE][;ARG=VALUE]")
        for pair in filter(None, rest.split(";")):
            arg, eq, values = pair.partition("=")
            if not eq:
                raise ValueError(f"extractor args {item!r}: {pair!r} has no '='")
            out.setdefault(key.strip().lower(), {})[arg.strip().replace("-", "_")] = values.split(",")
    return out


def parse_rate(limit: str | None) -> int | None:
    """``--limit-rate`` in bytes/s by yt-dlp's own parser (``50K``, ``4.2M``, ``1048576``); None when unset.

    Raises:
        ValueError: when yt-dlp would refuse the value, or it is not above 0.
    """
    if limit is None:
        return None
    from yt_dlp.utils import parse_bytes  # (here, not above: importing yt-dlp costs a run without a rate ~0.3 s)

    rate = parse_bytes(limit.strip())
    if rate is None or rate <= 0:
        raise ValueError(f"--limit-rate {limit!r}: expected bytes per second above 0, e.g. 50K, 4.2M or 1048576")
    return rate


def ydl_params(opts: DownloadOptions, outdir: Path, video_id: str, logger) -> dict:
    """The yt-dlp parameter dict for one download into `outdir`."""
    params = {
        "format": opts.format,
        # a '%' of the folder (or id) is literal text, not an output-template field
        "outtmpl": {"default": str(outdir / f"{video_id}.").replace("%", "%%") + "%(ext)s"},
        "writeinfojson": True,
        "noplaylist": True,
        "quiet": True,
        "no_warnings": False,
        "noprogress": True,
        "logger": logger,
        "retries": 3,
        "fragment_retries": 3,
        "socket_timeout": opts.socket_timeout,
        "continuedl": True,
        "cachedir": False,
    }
    extra = {"sleep_interval": opts.sleep_interval, "max_sleep_interval": opts.max_sleep_interval,
             "ratelimit": parse_rate(opts.limit_rate), "cookiefile": opts.cookies, "proxy": opts.proxy}
    params.update({k: v for k, v in extra.items() if v is not None})
    if opts.cookies_from_browser:
        params["cookiesfrombrowser"] = tuple(opts.cookies_from_browser.split(":"))
    if opts.extractor_args:
        params["extractor_args"] = parse_extractor_args(opts.extractor_args)
    return params


class _Log:
    """Collects yt-dlp's messages instead of printing them (progress bars own the terminal)."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def debug(self, msg: str) -> None:
        pass

    info = warning = debug

    def error(self, msg: str) -> None:
        self.errors.append(msg)


def _yt_dlp_version() -> str:
    from yt_dlp.version import __version__

    return f"yt-dlp {__version__}"


SECRET_KEYS = frozenset({"cookies", "http_headers"})  # what info.json never holds: credentials sent with requests


def scrub_info(obj):
    """`obj` (yt-dlp's info dict) without the `SECRET_KEYS`, at every level (``formats`` included).

    The password of every URL in it is redacted too (`curate.util.redact_url`).
    """
    if isinstance(obj, dict):
        return {k: scrub_info(v) for k, v in obj.items() if k not in SECRET_KEYS}
    if isinstance(obj, (list, tuple)):
        return [scrub_info(v) for v in obj]
    if isinstance(obj, str) and "@" in obj:  # a URL, or a bare user:password@host (``webpage_url_domain``)
        return re.sub(r"^([^/@:\s]+):[^/@\s]*@(?=[^/\s]+$)", r"\1:***@", redact_url(obj))
    return obj


@functools.cache
def _private_ydl() -> type:
    """yt-dlp's YoutubeDL, sanitizing the info it writes (``.info.json``) of cookies and request headers."""
    import yt_dlp

    class PrivateYoutubeDL(yt_dlp.YoutubeDL):
        @staticmethod
        def sanitize_info(info_dict, remove_private_keys=False):
            return scrub_info(yt_dlp.YoutubeDL.sanitize_info(info_dict, remove_private_keys))

    return PrivateYoutubeDL


def link_local_target(url: str) -> str | None:
    """The link-local address (169.254.0.0/16, fe80::/10) that ``url``'s host name resolves to, if any.

    The manifest already refuses such addresses written out (`curate.manifest.link_local`); this catches a
    name that resolves to one (``metadata.google.internal``, wildcard DNS like ``*.nip.io``). A name that does
    not resolve here is left to yt-dlp (it may go through ``--proxy``). Redirects, and a name that resolves
    otherwise when yt-dlp connects, are refused at the connection (`curate.download.guard`).
    """
    host = urlparse(url).hostname
    if not host:
        return None
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError):
        return None
    for *_, sockaddr in infos:
        address = str(sockaddr[0]).split("%")[0]
        if link_local(address):
            return address
    return None


def _attempt(row: ManifestRow, opts: DownloadOptions, work: Path) -> tuple[str, str | None, dict]:
    """One yt-dlp run. Returns (status, error, facts) where facts hold the file and format on success."""
    import yt_dlp

    if (address := link_local_target(row.url)) is not None:
        return LINK_LOCAL, (f"{urlparse(row.url).hostname} resolves to the link-local address {address} "
                            "(cloud metadata services): refused"), {}
    log = _Log()
    work.mkdir(parents=True, exist_ok=True)
    try:
        with guarded() as refused, private_cookies(opts.cookies) as cookies, \
                _private_ydl()(ydl_params(replace(opts, cookies=cookies), work, row.video_id, log)) as ydl:
            info = ydl.extract_info(row.url, download=True)
    except Exception as e:  # a yt-dlp bug or an unexpected network failure: still one row's problem
        if refused:  # a redirect (or a name) led to a link-local address: refused as the manifest refuses it
            return LINK_LOCAL, (f"{redact_url(row.url)} led (by a redirect or a host name) to the link-local "
                                f"address {refused[0]} (cloud metadata services): refused"), {}
        if isinstance(e, yt_dlp.utils.DownloadError):
            msg = str(e).removeprefix("ERROR: ").strip()
            return classify(msg), msg.splitlines()[0][:500], {}
        return classify(f"{type(e).__name__}: {e}"), f"{type(e).__name__}: {e}"[:500], {}
    downloads = info.get("requested_downloads") or [info]
    file = Path(downloads[0].get("filepath") or downloads[0].get("_filename") or "")
    if not file.is_file():
        return "download_error", "yt-dlp reported success but wrote no file", {}
    return OK, None, {"file": file, "format_id": info.get("format_id"), "info_json": work / f"{row.video_id}.info.json"}


def _backoff(attempt: int, status: str, opts: DownloadOptions) -> float:
    base = opts.long_backoff_s if status in LONG_BACKOFF else opts.backoff_s
    return base * (2 ** attempt) * (1 + 0.1 * random.random()) if base > 0 else 0.0


def _probe_record(file: Path) -> dict:
    from kbr.curate.video import probe  # (here: PyAV costs every `kbr curate` start-up ~0.2 s)

    p = probe(file)
    return {"duration_s": p.duration_s, "fps": p.fps, "width": p.width, "height": p.height, "vcodec": p.vcodec}


def verified(file: Path, rec: dict) -> bool:
    """True when `file` is the one `rec` describes; the checksum is recomputed only if size/mtime moved."""
    if not file.is_file():
        return False
    if rec.get("stamp") == file_stamp(file):
        return True
    return sha256_file(file) == rec.get("sha256")


def _finish(rec: dict, file: Path) -> dict:
    """Checksum and probe a complete file into `rec`; a file that does not probe becomes ``corrupt``."""
    from kbr.curate.video import VideoError

    try:
        rec.update(_probe_record(file), status=OK, error=None)
    except VideoError as e:
        rec.update(status="corrupt", error=str(e))
        return rec
    rec.update(sha256=sha256_file(file), bytes=file.stat().st_size, stamp=file_stamp(file))
    return rec


def _local(task: DownloadTask, prev: dict) -> dict:
    file = task.row.path
    if prev.get("status") == OK and verified(file, prev):
        return prev
    rec = {"video_id": task.row.video_id, "file": str(file), "downloader_version": "local", "format_id": None,
           "attempts": prev.get("attempts", 0) + 1}
    if not file.is_file():
        why = "not a regular file (a device, FIFO or socket)" if file.exists() else "path not found"
        return {**rec, "status": "missing_file", "error": f"{why}: {file}"}
    return _finish(rec, file)


def fetch_video(task: DownloadTask) -> StageResult:
    """Make sure one manifest row's video is on disk and verified; write and return its record.

    A full disk (or another write error) is an ``io_error`` row, not committed: the next run tries again.
    """
    try:
        return _fetch(task)
    except OSError as e:
        if not disk_error(e):
            raise
        return {"video_id": task.row.video_id, "status": IO_ERROR, "error": redact_url(f"{type(e).__name__}: {e}")}


def _fetch(task: DownloadTask) -> StageResult:
    row, opts = task.row, task.options
    rec_path = task.videos_dir / f"{row.video_id}.json"
    prev = read_json(rec_path) or {}
    if row.path is not None:
        rec = _local(task, prev)
    elif prev.get("status") == OK and prev.get("file") and verified(task.videos_dir / prev["file"], prev):
        rec = prev
    elif prev.get("status") and is_permanent(prev["status"]) and not opts.retry_failed:
        rec = prev
    else:
        rec = _download(task, prev)
    if rec != prev:
        atomic_write_json(rec_path, rec)
    return rec


def _download(task: DownloadTask, prev: dict) -> dict:
    row, opts = task.row, task.options
    work = task.videos_dir / f".tmp-{row.video_id}"
    rec = {"video_id": row.video_id, "url": redact_url(row.url), "downloader_version": _yt_dlp_version(),
           "attempts": prev.get("attempts", 0), "corrupt_downloads": prev.get("corrupt_downloads", 0)}
    for n in range(opts.retries + 1):
        rec["attempts"] += 1
        try:
            with slot(task.limiter, f"{row.video_id}:{n}:{os.getpid()}:{uuid.uuid4().hex[:8]}"):
                status, error, facts = _attempt(row, opts, work)
        except LimiterGone as e:  # no budget to download under: not fetched this run, retried by the next
            rec.update(status="download_error", error=f"{e}: not downloaded, the next run tries again")
            return rec
        if status == OK:
            break
        rec.update(status=status, error=redact_url(error or "") or None)
        delay = _backoff(n, status, opts)
        if status in LONG_BACKOFF and task.limiter is not None:
            try:
                task.limiter.pause(delay)  # the egress IP is flagged: every worker waits, not just this one
            except LimiterGone:
                pass
        if status == IO_ERROR:  # a full disk: the partial file would keep it full (and the index unwritten)
            shutil.rmtree(work, ignore_errors=True)
            return rec
        if is_permanent(status) or n == opts.retries:
            shutil.rmtree(work, ignore_errors=True) if is_permanent(status) else None
            return rec
        time.sleep(delay)
    file = task.videos_dir / f"{row.video_id}{facts['file'].suffix}"
    commit(facts["file"], file)  # synced before its record (committed by the caller) can say it is there
    if facts["info_json"].is_file():
        commit(facts["info_json"], task.videos_dir / f"{row.video_id}.info.json")
    shutil.rmtree(work, ignore_errors=True)
    rec.update(file=file.name, format_id=facts["format_id"])
    rec = _finish(rec, file)
    if rec["status"] != OK:
        file.unlink(missing_ok=True)  # a corrupt download is fetched again by the next run ...
        rec = _count_corrupt(rec)  # ... unless it keeps coming corrupt
    return rec


CORRUPT_UPSTREAM_AFTER = 3  # fresh downloads found corrupt before the source itself is deemed broken


def _count_corrupt(rec: dict) -> dict:
    """`rec` with one more fresh download found ``corrupt``; the `CORRUPT_UPSTREAM_AFTER`-th makes it permanent."""
    n = rec.get("corrupt_downloads", 0) + 1
    rec = {**rec, "corrupt_downloads": n}
    if rec.get("status") == "corrupt" and n >= CORRUPT_UPSTREAM_AFTER:
        rec.update(status=CORRUPT_UPSTREAM, error=f"{rec.get('error')} (corrupt in {n} fresh downloads: the "
                   "source itself is damaged; not fetched again unless --retry-failed)")
    return rec


def invalidate(videos_dir: Path, video_id: str, status: str, error: str) -> None:
    """Mark a downloaded file bad after a later stage found it broken, so the next run fetches it again."""
    rec_path = videos_dir / f"{video_id}.json"
    rec = read_json(rec_path)
    if not rec or not rec.get("url"):
        return  # local files are the user's: never deleted
    if rec.get("file"):
        (videos_dir / rec["file"]).unlink(missing_ok=True)
    new = {**rec, "status": status, "error": error}
    if status == "corrupt" and rec.get("status") == OK:  # this download was taken for good until now
        new = _count_corrupt(new)
    atomic_write_json(rec_path, new)
