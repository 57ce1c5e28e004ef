"""The download stage's pieces: failure classes, the format selector, yt-dlp options, retries."""

import pytest
import yt_dlp

from kbr.curate.download.fetch import (
    FORMAT,
    DownloadOptions,
    DownloadTask,
    fetch_video,
    parse_extractor_args,
    ydl_params,
)
from kbr.curate.manifest import ManifestRow
from kbr.curate.status import classify, is_permanent


@pytest.mark.parametrize("message, status", [
    ("[youtube] oSmUI3m2kLk: Private video. Sign in if you've been granted access to this video", "private"),
    ("[youtube] XCeeGLx_zX4: Video unavailable. This video has been removed by the uploader", "removed"),
    ("[youtube] XCeeGLx_zX4: Video unavailable", "unavailable"),
    ("[youtube] abc: Sign in to confirm you’re not a bot. Use --cookies-from-browser", "bot_check"),
    ("[youtube] abc: Video unavailable. This content isn’t available, try again later.", "rate_limited"),
    ("Unable to download webpage: HTTP Error 429: Too Many Requests", "rate_limited"),
    ("[youtube] abc: Requested format is not available. Use --list-formats", "format_missing"),
    ("Unable to download webpage: HTTP Error 404: Not Found", "not_found"),
    ("unable to download video data: HTTP Error 403: Forbidden", "http_error"),
    ("Unable to download webpage: <urlopen error timed out>", "timeout"),
    ("[youtube] abc: Sign in to confirm your age. This video may be inappropriate for some users.", "age_restricted"),
    ("something nobody has seen before", "download_error"),
])
def test_classify(message, status):
    assert classify(message) == status


def test_permanence():
    assert is_permanent("private") and is_permanent("not_found") and is_permanent("too_short")
    assert not is_permanent("rate_limited") and not is_permanent("http_error") and not is_permanent("corrupt")


def _fmt(fid, height, vcodec, acodec="none", ext="mp4"):
    return {"format_id": fid, "url": f"https://example.invalid/{fid}", "ext": ext, "height": height,
            "width": height and height * 16 // 9, "vcodec": vcodec, "acodec": acodec, "protocol": "https"}


YT_FORMATS = [
    _fmt("18", 360, "avc1.42001E", "mp4a.40.2"), _fmt("134", 360, "avc1.4d401e"), _fmt("135", 480, "avc1.4d401f"),
    _fmt("136", 720, "avc1.4d401f"), _fmt("298", 720, "avc1.4d4020"), _fmt("137", 1080, "avc1.640028"),
    _fmt("399", 720, "av01.0.05M.08"), _fmt("247", 720, "vp9", ext="webm"), _fmt("248", 1080, "vp9", ext="webm"),
    _fmt("140", None, "none", "mp4a.40.2"),
]


def select(formats):
    info = {"id": "oSmUI3m2kLk", "title": "t", "extractor": "youtube", "extractor_key": "Youtube",
            "webpage_url": "https://www.youtube.com/watch?v=oSmUI3m2kLk", "formats": formats}
    with yt_dlp.YoutubeDL({"format": FORMAT, "quiet": True, "simulate": True}) as ydl:
        return ydl.process_ie_result(info, download=False)["format_id"]


@pytest.mark.parametrize("drop, chosen", [
    ((), "136"),  # the paper's 1280x720 H.264 video-only stream
    (("136",), "298"),  # another 720p H.264 video-only stream
    (("136", "298"), "247"),  # no 720p H.264: 720p VP9 beats 480p H.264 and slow-to-decode AV1
    (("136", "298", "247", "134", "135", "137", "248", "399"), "18"),  # only a combined stream left
])
def test_format_selector_prefers_itag_136_then_falls_back(drop, chosen):
    assert select([f for f in YT_FORMATS if f["format_id"] not in drop]) == chosen


def test_extractor_args_and_pass_through(tmp_path):
    assert parse_extractor_args(("youtube:player_client=web,android;skip=dash",)) == {
        "youtube": {"player_client": ["web", "android"], "skip": ["dash"]}}
    with pytest.raises(ValueError, match="expected KEY:ARG=VALUE"):
        parse_extractor_args(("nocolon",))
    opts = DownloadOptions(cookies="c.txt", proxy="socks5://127.0.0.1:1080", limit_rate="4M", sleep_interval=2,
                           cookies_from_browser="firefox:default", extractor_args=("youtube:player_client=web",))
    p = ydl_params(opts, tmp_path, "abc", logger=None)
    assert p["cookiefile"] == "c.txt" and p["proxy"] == "socks5://127.0.0.1:1080" and p["ratelimit"] == 4 << 20
    assert p["sleep_interval"] == 2 and p["cookiesfrombrowser"] == ("firefox", "default")
    assert p["extractor_args"] == {"youtube": {"player_client": ["web"]}} and p["writeinfojson"]


def test_transient_failures_are_retried_with_backoff(tmp_path, server):
    row = ManifestRow("busy", "natural", url=server.url("status/429/busy.mp4"))
    rec = fetch_video(DownloadTask(row, tmp_path, DownloadOptions(retries=2, backoff_s=0, long_backoff_s=0)))
    assert (rec["status"], rec["attempts"]) == ("rate_limited", 3)
    assert "429" in rec["error"]
    row = ManifestRow("err", "natural", url=server.url("status/503/x.mp4"))
    rec = fetch_video(DownloadTask(row, tmp_path, DownloadOptions(retries=0)))
    assert (rec["status"], rec["attempts"]) == ("http_error", 1)
    assert (tmp_path / "err.json").is_file()


def test_verified_file_is_not_fetched_again_but_a_changed_one_is(tmp_path, server):
    row = ManifestRow("v", "natural", url=server.url("v25.mp4"))
    task = DownloadTask(row, tmp_path, DownloadOptions(retries=0))
    first = fetch_video(task)
    assert first["status"] == "ok" and (tmp_path / "v.mp4").is_file()
    server.requests.clear()
    assert fetch_video(task) == first and server.requests == []
    with open(tmp_path / "v.mp4", "r+b") as f:  # bit rot: same size, new content
        f.seek(2000)
        f.write(b"\xff" * 16)
    again = fetch_video(task)
    assert server.requests and again["sha256"] == first["sha256"] and again["attempts"] == 2
