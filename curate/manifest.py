"""Manifests: one CSV row per video, keyed by its id, validated in full before any work starts.

Columns: ``video_id``, ``url`` or ``path`` (one of them per row), ``category``, ``subcategory``, and
optional ``seq`` (the original 5-digit sequence number), ``trim_start_s``, ``trim_end_s``. A ``path`` is
a local video file, relative to the manifest's folder unless absolute. Lines starting with ``#`` are
comments. The file must be UTF-8, and its stem (a safe name, `SAFE_NAME`) names the dataset's folder.
Refused at validation, before any work: unsafe ids, ids that differ only in case (they collide on macOS
and Windows file systems), non-finite or negative trims, a ``path`` that is a directory, and URLs to
link-local addresses (169.254.0.0/16, fe80::/10: the cloud metadata services).
"""

from __future__ import annotations

import csv
import difflib
import io
import ipaddress
import math
import re
import socket
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlparse

REQUIRED = ("video_id", "category")
OPTIONAL = ("url", "path", "subcategory", "seq", "trim_start_s", "trim_end_s")
SAFE_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
CONTROL = re.compile("[\x00-\x08\x0a-\x1f\x7f\x85\u2028\u2029]")  # line breaks (Unicode's too), NUL; a tab strips
SAFE_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}$")  # a dataset name (the manifest's stem): a folder
YOUTUBE_ID = re.compile(r"^[A-Za-z0-9_-]{11}$")
YOUTUBE_HOSTS = {"youtube.com", "www.youtube.com", "m.youtube.com", "music.youtube.com", "youtu.be"}


class ManifestError(ValueError):
    """Raised with one line per refused row: ``<file>:<line>: <reason>``."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class ManifestRow:
    """One validated video. `line` is the CSV line number (header = 1), for error messages."""

    video_id: str
    category: str
    subcategory: str = ""
    url: str | None = None
    path: Path | None = None
    seq: str | None = None
    trim_start_s: float | None = None
    trim_end_s: float | None = None
    line: int = 0

    @property
    def source(self) -> str:
        """The URL to download, else the local path."""
        return self.url if self.url else str(self.path)


def youtube_id(url: str) -> str | None:
    """The video id in a YouTube URL (``watch?v=``, ``youtu.be/``, ``/shorts/``, ``/embed/``), else None."""
    parts = urlparse(url)
    host = (parts.hostname or "").lower()
    if host not in YOUTUBE_HOSTS:
        return None
    if host == "youtu.be":
        return parts.path.strip("/").split("/")[0] or None
    if parts.path == "/watch":
        return (parse_qs(parts.query).get("v") or [None])[0]
    m = re.match(r"^/(shorts|embed|live|v)/([^/?#]+)", parts.path)
    return m.group(2) if m else None


def _number(value: str, field: str) -> tuple[float | None, str | None]:
    if value.strip() == "":
        return None, None
    try:
        x = float(value)
    except ValueError:
        return None, f"{field} {value!r} is not a number"
    if not (math.isfinite(x) and x >= 0):  # refuses NaN and inf too
        return None, f"{field} {value!r} must be >= 0 and finite"
    return x + 0.0, None  # -0 is 0


def _embedded_ipv4(ip: ipaddress.IPv6Address) -> ipaddress.IPv4Address | None:
    """The IPv4 address an IPv6 one carries: mapped, compatible (``::a.b.c.d``), NAT64, 6to4 or Teredo."""
    n = int(ip)
    if ip.ipv4_mapped is not None:
        return ip.ipv4_mapped
    if n >> 32 == 0 and n > 1:  # IPv4-compatible ::a.b.c.d (deprecated, still routed by some stacks)
        return ipaddress.IPv4Address(n & 0xFFFFFFFF)
    if ip in ipaddress.ip_network("64:ff9b::/96") or ip in ipaddress.ip_network("64:ff9b:1::/48"):  # NAT64
        return ipaddress.IPv4Address(n & 0xFFFFFFFF)
    if ip.sixtofour is not None:
        return ip.sixtofour
    if ip.teredo is not None:
        return ip.teredo[1]
    return None


def link_local(host: str) -> bool:
    """True when `host` is a link-local IP address (169.254.0.0/16, fe80::/10), in any form a resolver takes.

    IPv4 is parsed as ``inet_aton`` does (``2852039166`` and ``0xa9.0xfe.0xa9.0xfe`` are 169.254.169.254), after
    percent-decoding and without a trailing dot (``169.254.169.254.``); an IPv6 address that carries an IPv4
    one (mapped, ``::169.254.x.x``, NAT64 ``64:ff9b::``, 6to4, Teredo) counts by that IPv4 address. Host names
    are not resolved.
    """
    host = unquote(host).strip().removesuffix(".").strip("[]")
    try:
        ip: ipaddress.IPv4Address | ipaddress.IPv6Address = ipaddress.IPv4Address(socket.inet_aton(host))
    except (OSError, ValueError):
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            return False
    if isinstance(ip, ipaddress.IPv6Address):
        ip = _embedded_ipv4(ipaddress.IPv6Address(int(ip))) or ip
    return ip.is_link_local


def url_host(url: str) -> tuple[str | None, str | None]:
    """``(host or None, None)`` of a well-formed URL, else ``(None, why)``: one line, never an exception."""
    try:
        parts = urlparse(url)
        host, _ = parts.hostname, parts.port  # both raise ValueError on a malformed netloc
    except ValueError as e:
        return None, f"url {url!r} is not a valid URL ({e})"
    return host, None


def parse_row(raw: dict[str, str], line: int, base: Path) -> tuple[ManifestRow | None, list[str]]:
    """Validate one CSV record. Returns the row (None when refused) and the reasons it was refused."""
    get = {k: (raw.get(k) or "").strip() for k in REQUIRED + OPTIONAL}
    errors: list[str] = []
    for k in ("video_id", "url", "path", "seq"):  # names files and requests: a quoted line break or a NUL is refused
        if CONTROL.search(raw.get(k) or ""):
            errors.append(f"{k} {raw[k]!r} holds a line break or control character")
    if errors:
        return None, errors
    vid = get["video_id"]
    if not SAFE_ID.fullmatch(vid):
        errors.append(f"video_id {vid!r} is not a safe file name (1-64 of A-Z a-z 0-9 _ -)")
    if not get["category"]:
        errors.append("category is empty")
    url, path = get["url"] or None, get["path"] or None
    if bool(url) == bool(path):
        errors.append("give exactly one of url or path")
    host, bad_url = url_host(url) if url else (None, None)
    if url:
        scheme = urlparse(url).scheme.lower() if not bad_url else ""
        if bad_url:
            errors.append(bad_url)
        elif scheme not in ("http", "https"):
            errors.append(f"url scheme {scheme or '(none)'!r} is not http or https")
        elif not host:
            errors.append(f"url {url!r} has no host")
        elif link_local(host or ""):
            errors.append(f"url {url!r} points to a link-local address (169.254.0.0/16, fe80::/10: cloud "
                          "metadata services): refused")
        else:
            yid = youtube_id(url)
            host = (urlparse(url).hostname or "").lower()
            if host in YOUTUBE_HOSTS and (yid is None or not YOUTUBE_ID.match(yid)):
                errors.append(f"url {url!r} holds no valid YouTube video id")
            elif yid is not None and yid != vid:
                errors.append(f"video_id {vid!r} disagrees with the url's id {yid!r}")
    trims = {}
    for field in ("trim_start_s", "trim_end_s"):
        trims[field], err = _number(get[field], field)
        if err:
            errors.append(err)
    if errors:
        return None, errors
    file = None
    if path:
        file = Path(path) if Path(path).is_absolute() else (base / path).absolute()
        if file.is_dir():
            return None, [f"path {path!r} is a directory, not a video file"]
        if file.exists() and not file.is_file():  # /dev/zero, a FIFO, a socket: would be read for ever or block
            return None, [f"path {path!r} is not a regular file (a device, FIFO or socket), not a video file"]
    row = ManifestRow(vid, get["category"], get["subcategory"], url, file, get["seq"] or None,
                      trims["trim_start_s"], trims["trim_end_s"], line)
    return row, []


def header_problems(header: list[str]) -> list[str]:
    """What is wrong with a manifest's column names: unknown (with the nearest known name), duplicate, unnamed."""
    known = REQUIRED + OPTIONAL
    out, first = [], {}
    for i, name in enumerate(header, 1):
        if name in first:
            out.append(f"column {name!r} appears twice (columns {first[name]} and {i})")
        elif not name:
            out.append(f"column {i} has no name")
        elif name not in known:
            near = difflib.get_close_matches(name, known, n=1)
            hint = f"did you mean {near[0]!r}?" if near else f"the columns are {', '.join(known)}"
            out.append(f"unknown column {name!r}: {hint}")
        first.setdefault(name, i)
    return out


def check_files(rows: list[ManifestRow], path: Path) -> list[ManifestRow]:
    """`rows`, or ManifestError with one line per row whose local ``path`` is not there (``kbr curate validate``).

    A run does not refuse them: such a row becomes a ``missing_file`` failure and the others carry on.
    """
    missing = [f"{path}:{r.line}: path {str(r.path)!r} not found" for r in rows if r.path and not r.path.is_file()]
    if missing:
        raise ManifestError(missing)
    return rows


def csv_rows(reader: csv.DictReader, path: Path, numbered: list[tuple[int, str]]):
    """``(line, row)`` for each row of ``reader``, ``line`` the file's number of the row's first line.

    ``numbered`` holds the file's line numbers of the lines the reader reads, so a quoted field over two lines
    does not shift the numbers of later rows. A row the csv module cannot parse (an over-long field, a NUL
    byte) raises ManifestError naming its line.
    """
    it = iter(reader)
    while True:
        first = min(reader.line_num, len(numbered) - 1)  # lines read so far: the header, earlier rows
        try:
            row = next(it)
        except StopIteration:
            return
        except csv.Error as e:
            raise ManifestError([f"{path}:{numbered[first][0]}: not a readable CSV row ({e})"]) from None
        yield numbered[first][0], row


def read_manifest(path: str | Path) -> list[ManifestRow]:
    """Read and validate a manifest; raise ManifestError listing every refused row."""
    path = Path(path)
    if not SAFE_NAME.match(path.stem):
        raise ManifestError([f"{path}: the file's stem {path.stem!r} is not a safe dataset name (it names the "
                             "folder ROOT/<stem>): rename the file to 1-64 of A-Z a-z 0-9 . _ -, not starting "
                             "with '.'"])
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ManifestError([f"{path}: cannot read manifest ({e.strerror or e})"]) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise ManifestError([f"{path}:{line}: not UTF-8 text (byte 0x{data[e.start]:02x}); save the manifest as "
                             "UTF-8"]) from None
    # lines starting with '#' are comments (the CribsTV template rows); line numbers stay the file's own
    # lines end at \n, \r\n or \r only, as the csv module reads them: str.splitlines would also cut at a form
    # feed, \x85 or U+2028 inside a field (a row split in two, in silence)
    lines = io.StringIO(text, newline="").readlines()
    numbered = [(i, ln) for i, ln in enumerate(lines, start=1)  # a quoted line break stays
                if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise ManifestError([f"{path}: manifest is empty"])
    reader = csv.DictReader([ln for _, ln in numbered])
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in REQUIRED if c not in header]
    if "url" not in header and "path" not in header:
        missing.append("url or path")
    if missing:
        raise ManifestError([f"{path}:{numbered[0][0]}: missing column(s): {', '.join(missing)}"])
    bad = header_problems(header)
    if bad:
        raise ManifestError([f"{path}:{numbered[0][0]}: {e}" for e in bad])
    reader.fieldnames = header
    rows, problems, seen, folded = [], [], {}, {}
    for number, raw in csv_rows(reader, path, numbered):
        row, errors = parse_row(raw, number, path.parent)
        if raw.get(None):  # more fields than the header has columns: their values would be dropped
            errors = [f"{len(header) + len(raw[None])} fields, the header has {len(header)} columns"]
        if row is not None and row.video_id in seen:
            errors = [f"duplicate video_id {row.video_id!r} (first on line {seen[row.video_id]})"]
        elif row is not None and row.video_id.lower() in folded:
            other, line = folded[row.video_id.lower()]
            errors = [f"video_id {row.video_id!r} differs from {other!r} (line {line}) only in case: their files "
                      "collide on case-insensitive file systems (macOS, Windows)"]
        problems += [f"{path}:{number}: {e}" for e in errors]
        if not errors:
            seen[row.video_id] = number
            folded[row.video_id.lower()] = (row.video_id, number)
            rows.append(row)
    if problems:
        raise ManifestError(problems)
    if not rows:
        raise ManifestError([f"{path}: manifest has no rows (lines starting with # are comments)"])
    return rows
