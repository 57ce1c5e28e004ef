"""Outcome classes of a video and the rule that maps downloader messages onto them.

A *permanent* failure is not retried by the next run (unless ``--retry-failed``); a *transient* one is.
"""

from __future__ import annotations

import re
from typing import TypedDict


class _StageResultRequired(TypedDict):
    video_id: str
    status: str  # ``ok`` or a failure class below
    error: str | None


class StageResult(_StageResultRequired, total=False):
    """What a stage worker returns for one video; stages add their own keys (``n_frames``, ``fx``, ...)."""

    cached: bool  # the committed result was reused, nothing was redone


OK = "ok"
LOST = "worker_lost"  # the worker process died (killed, out of memory) more often than the executor retries
CRASHED = "worker_error"  # the worker function raised (a bug): reported, not retried within the run
IO_ERROR = "io_error"  # the disk's fault (full, read-only): retried by the next run
RERUN = frozenset({LOST, CRASHED})  # recorded by the executor, not the worker: a later run always redoes them
CORRUPT_UPSTREAM = "corrupt_upstream"  # a URL whose file came corrupt in 3 fresh downloads (curate.download.fetch)
LINK_LOCAL = "link_local"  # a URL host that resolves to a link-local address (curate.download.fetch)
PERMANENT = frozenset({"unavailable", "private", "removed", "not_found", "format_missing", "age_restricted",
                       "geo_blocked", "too_short", "no_shots", "live", CORRUPT_UPSTREAM, LINK_LOCAL})
TRANSIENT = frozenset({"rate_limited", "bot_check", "http_error", "timeout", "corrupt", "download_error",
                       "missing_file", "io_error", "shot_error", "not_detected", "not_extracted", "stale", *RERUN})
LONG_BACKOFF = frozenset({"rate_limited", "bot_check"})

# First match wins: the specific YouTube phrasings before the generic HTTP ones.
_RULES: list[tuple[str, str]] = [
    (r"No space left on device|Disk quota exceeded|Errno 28\b|Read-only file system", "io_error"),  # ours, not theirs
    (r"not a bot|confirm you.re not a bot|captcha", "bot_check"),
    (r"HTTP Error 429|Too Many Requests|rate.?limit|try again later", "rate_limited"),
    (r"private video|video is private", "private"),
    (r"confirm your age|age.restricted|inappropriate for some users", "age_restricted"),
    (r"not (made )?available in your country|geo.?restrict", "geo_blocked"),
    (r"has been removed|account .* terminated|no longer available|removed by the uploader", "removed"),
    (r"live event will begin|is a live stream|premieres in", "live"),
    (r"requested format is not available|no video formats found", "format_missing"),
    (r"video unavailable|is not available|content isn.t available", "unavailable"),
    (r"HTTP Error (404|410)", "not_found"),
    (r"HTTP Error \d{3}", "http_error"),
    (r"timed? ?out|TimeoutError|Read timed out", "timeout"),
]


def classify(message: str) -> str:
    """Failure class for a downloader error text; ``download_error`` when nothing more specific fits."""
    for pattern, status in _RULES:
        if re.search(pattern, message, flags=re.IGNORECASE):
            return status
    return "download_error"


def is_permanent(status: str) -> bool:
    """True for a failure class the next run does not retry."""
    return status in PERMANENT
