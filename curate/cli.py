"""``kbr curate``: download -> frames -> index over a manifest.

Exit status: 0 when every row is ``ok``, 1 when some rows failed but the run completed, 2 on invalid
input (a bad manifest or option).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from curate.download import FORMAT, DownloadOptions, parse_extractor_args
from curate.manifest import ManifestError, read_manifest

app = typer.Typer(help="Rebuild SlowTV-style datasets from URL manifests.", no_args_is_help=True,
                  add_completion=False)

Manifest = Annotated[Path, typer.Argument(help="manifest CSV; its file stem names the dataset")]
Root = Annotated[Path, typer.Option("--root", help="data root")]
Jobs = Annotated[int, typer.Option("--jobs", "-j", min=1, help="videos processed in parallel (processes)")]
TrimS = Annotated[float | None, typer.Option("--trim-s", min=0, help="trim at both ends, s (default 300); "
                                             "rows with their own trim_start_s/trim_end_s keep them")]
TrimStart = Annotated[float | None, typer.Option("--trim-start-s", min=0, help="trim at the start, s")]
TrimEnd = Annotated[float | None, typer.Option("--trim-end-s", min=0, help="trim at the end, s")]
Fps = Annotated[float, typer.Option("--fps", min=0.001, help="sampling grid rate")]
Keep = Annotated[int, typer.Option("--keep", min=1, help="consecutive grid frames kept ...")]
Every = Annotated[int, typer.Option("--every", min=1, help="... out of every this many")]
ImageFormat = Annotated[str, typer.Option("--image-format", help="jpg or png")]
Quality = Annotated[int, typer.Option("--jpeg-quality", min=1, max=100)]
ValFrac = Annotated[float, typer.Option("--val-frac", min=0, max=1, help="train/val split point per video")]
SplitGap = Annotated[int, typer.Option("--split-gap", min=0, help="frames left out on each side of the split")]
NoSeek = Annotated[bool, typer.Option("--no-seek", help="decode every frame instead of seeking past gaps")]
Format = Annotated[str, typer.Option("--format", help="yt-dlp format selector")]
Retries = Annotated[int, typer.Option("--retries", min=0, help="extra attempts for transient failures")]
Backoff = Annotated[float, typer.Option("--backoff-s", min=0, help="first backoff, doubled per attempt")]
LongBackoff = Annotated[float, typer.Option("--long-backoff-s", min=0, help="first backoff after a rate "
                                            "limit or bot check")]
RetryFailed = Annotated[bool, typer.Option("--retry-failed", help="also retry permanent failures")]
Sleep = Annotated[float | None, typer.Option("--sleep-interval", min=0, help="yt-dlp: sleep before each download")]
MaxSleep = Annotated[float | None, typer.Option("--max-sleep-interval", min=0)]
LimitRate = Annotated[str | None, typer.Option("--limit-rate", help="yt-dlp: max bytes/s, e.g. 4M")]
Timeout = Annotated[float, typer.Option("--socket-timeout", min=1)]
Cookies = Annotated[str | None, typer.Option("--cookies", help="yt-dlp: Netscape cookies file")]
Browser = Annotated[str | None, typer.Option("--cookies-from-browser", help="yt-dlp: BROWSER[:PROFILE]")]
Proxy = Annotated[str | None, typer.Option("--proxy", help="yt-dlp: proxy URL")]
ExtArgs = Annotated[list[str] | None, typer.Option("--extractor-args", help="yt-dlp: KEY:ARG=VAL;ARG=VAL")]


def _fail(msg: str) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(2)


def _load(manifest: Path) -> list:
    try:
        return read_manifest(manifest)
    except ManifestError as e:
        for line in e.problems:
            typer.echo(f"error: {line}", err=True)
        raise typer.Exit(2) from None


def _config(manifest: Path, root: Path, jobs: int, trim_s, trim_start_s, trim_end_s, fps, keep, every,
            image_format, jpeg_quality, val_frac, split_gap, no_seek, download: DownloadOptions | None = None):
    from curate.pipeline import CurateConfig

    if image_format not in ("jpg", "png"):
        raise _fail(f"--image-format {image_format!r}: choose jpg or png")
    if keep > every:
        raise _fail(f"--keep {keep} is larger than --every {every}")
    start = trim_start_s if trim_start_s is not None else trim_s if trim_s is not None else 300.0
    end = trim_end_s if trim_end_s is not None else trim_s if trim_s is not None else 300.0
    fps_str = str(int(fps)) if float(fps).is_integer() else str(fps)
    return CurateConfig(root=root, dataset=manifest.stem, jobs=jobs, fps=fps_str, keep=keep, every=every,
                        trim_start_s=start, trim_end_s=end, image_format=image_format, jpeg_quality=jpeg_quality,
                        val_frac=val_frac, split_gap=split_gap, seek=not no_seek,
                        download=download or DownloadOptions())


def _download_options(fmt, retries, backoff_s, long_backoff_s, retry_failed, sleep_interval, max_sleep_interval,
                      limit_rate, socket_timeout, cookies, cookies_from_browser, proxy, extractor_args):
    ext = tuple(extractor_args or ())
    try:
        parse_extractor_args(ext)
    except ValueError as e:
        raise _fail(str(e)) from None
    return DownloadOptions(format=fmt, retries=retries, backoff_s=backoff_s, long_backoff_s=long_backoff_s,
                           retry_failed=retry_failed, sleep_interval=sleep_interval,
                           max_sleep_interval=max_sleep_interval, limit_rate=limit_rate,
                           socket_timeout=socket_timeout, cookies=cookies, cookies_from_browser=cookies_from_browser,
                           proxy=proxy, extractor_args=ext)


def _finish(rows, cfg, stages) -> None:
    from curate.pipeline import console, run
    from curate.report import print_summary, stats, write_report

    cfg.data_dir.mkdir(parents=True, exist_ok=True)
    videos, frames = run(rows, cfg, stages)
    s = stats(videos, frames, float(cfg.fps))
    write_report(s, cfg.data_dir)
    print_summary(s, cfg.dataset, console)
    raise typer.Exit(0 if s["videos"]["ok"] == s["videos"]["total"] else 1)


@app.command("all")
def all_(manifest: Manifest, root: Root = Path("data"), jobs: Jobs = 1, trim_s: TrimS = None,
         trim_start_s: TrimStart = None, trim_end_s: TrimEnd = None, fps: Fps = 10, keep: Keep = 100,
         every: Every = 250, image_format: ImageFormat = "jpg", jpeg_quality: Quality = 95,
         val_frac: ValFrac = 0.9, split_gap: SplitGap = 100, no_seek: NoSeek = False, fmt: Format = FORMAT,
         retries: Retries = 2, backoff_s: Backoff = 10.0, long_backoff_s: LongBackoff = 600.0,
         retry_failed: RetryFailed = False, sleep_interval: Sleep = None, max_sleep_interval: MaxSleep = None,
         limit_rate: LimitRate = None, socket_timeout: Timeout = 30.0, cookies: Cookies = None,
         cookies_from_browser: Browser = None, proxy: Proxy = None, extractor_args: ExtArgs = None) -> None:
    """Download -> frames -> index: writes ROOT/<dataset>/index/{videos,frames}.parquet."""
    rows = _load(manifest)
    dl = _download_options(fmt, retries, backoff_s, long_backoff_s, retry_failed, sleep_interval,
                           max_sleep_interval, limit_rate, socket_timeout, cookies, cookies_from_browser, proxy,
                           extractor_args)
    cfg = _config(manifest, root, jobs, trim_s, trim_start_s, trim_end_s, fps, keep, every, image_format,
                  jpeg_quality, val_frac, split_gap, no_seek, dl)
    _finish(rows, cfg, ("download", "frames"))


@app.command()
def download(manifest: Manifest, root: Root = Path("data"), jobs: Jobs = 1, fmt: Format = FORMAT,
             retries: Retries = 2, backoff_s: Backoff = 10.0, long_backoff_s: LongBackoff = 600.0,
             retry_failed: RetryFailed = False, sleep_interval: Sleep = None, max_sleep_interval: MaxSleep = None,
             limit_rate: LimitRate = None, socket_timeout: Timeout = 30.0, cookies: Cookies = None,
             cookies_from_browser: Browser = None, proxy: Proxy = None, extractor_args: ExtArgs = None) -> None:
    """Download (or verify local files) only, then refresh the index."""
    rows = _load(manifest)
    dl = _download_options(fmt, retries, backoff_s, long_backoff_s, retry_failed, sleep_interval,
                           max_sleep_interval, limit_rate, socket_timeout, cookies, cookies_from_browser, proxy,
                           extractor_args)
    cfg = _config(manifest, root, jobs, None, None, None, 10, 100, 250, "jpg", 95, 0.9, 100, False, dl)
    _finish(rows, cfg, ("download",))


@app.command()
def frames(manifest: Manifest, root: Root = Path("data"), jobs: Jobs = 1, trim_s: TrimS = None,
           trim_start_s: TrimStart = None, trim_end_s: TrimEnd = None, fps: Fps = 10, keep: Keep = 100,
           every: Every = 250, image_format: ImageFormat = "jpg", jpeg_quality: Quality = 95,
           val_frac: ValFrac = 0.9, split_gap: SplitGap = 100, no_seek: NoSeek = False) -> None:
    """Extract frames of every downloaded video, then refresh the index."""
    rows = _load(manifest)
    cfg = _config(manifest, root, jobs, trim_s, trim_start_s, trim_end_s, fps, keep, every, image_format,
                  jpeg_quality, val_frac, split_gap, no_seek)
    _finish(rows, cfg, ("frames",))


@app.command()
def index(manifest: Manifest, root: Root = Path("data"), trim_s: TrimS = None, trim_start_s: TrimStart = None,
          trim_end_s: TrimEnd = None, fps: Fps = 10, keep: Keep = 100, every: Every = 250,
          image_format: ImageFormat = "jpg", jpeg_quality: Quality = 95, val_frac: ValFrac = 0.9,
          split_gap: SplitGap = 100) -> None:
    """Rebuild the Parquet indexes from what the other stages committed (the frame options must match)."""
    rows = _load(manifest)
    cfg = _config(manifest, root, 1, trim_s, trim_start_s, trim_end_s, fps, keep, every, image_format,
                  jpeg_quality, val_frac, split_gap, False)
    _finish(rows, cfg, ())


@app.command()
def validate(manifest: Manifest) -> None:
    """Check a manifest and print its row count per category."""
    from collections import Counter

    rows = _load(manifest)
    counts = Counter(r.category for r in rows)
    typer.echo(f"{manifest}: {len(rows)} rows ok (" + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + ")")
