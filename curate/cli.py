"""``kbr curate``: download -> [shots] -> frames -> index over a manifest.

Exit status: 0 when every row is ``ok`` (``download``: every row downloaded), 1 when some rows failed but
the run completed, 2 on invalid input (a bad manifest, rejects file, option or ``--root``), one line each.
Also 2, before any work, when another run holds the dataset (``--wait`` waits for it) or when the frames
on disk were made with other frame options (``--force`` re-extracts them); nothing is deleted then.

Options come in groups shared by several commands (`_with`), so that every stage command accepts the
same spelling of the same setting.
"""

from __future__ import annotations

import functools
import inspect
import math
from pathlib import Path
from typing import Annotated

import typer

from kbr.curate.config import ROpt, bounds  # ROpt: an option whose range error is one line, not typer's box
from kbr.curate.download.fetch import FORMAT, DownloadOptions, parse_extractor_args
from kbr.curate.download.limiter import Limits
from kbr.curate.executor import RayOptions, parse_resources
from kbr.curate.import_cli import app as import_app
from kbr.curate.manifest import ManifestError, check_files, read_manifest

app = typer.Typer(help="Rebuild SlowTV/CribsTV-style datasets from URL manifests.", no_args_is_help=True,
                  add_completion=False)
app.add_typer(import_app, name="import")  # curate/import_cli.py: KITTI raw, Mannequin Challenge

Opt = typer.Option

BASE = {
    "root": (Annotated[str, Opt("--root", help="data root")], "data"),  # text: '' must not pass as '.'
    "jobs": (Annotated[int, Opt("--jobs", "-j", **bounds("--jobs"),
                                help="videos processed in parallel (local executor: processes)")], 1),
    "kind": (Annotated[str | None, Opt("--kind", help="slowtv or cribstv; default: cribstv when the manifest's "
                                       "file name starts with 'cribstv', else slowtv")], None),
    "wait": (Annotated[bool, Opt("--wait", help="when another kbr curate run holds ROOT/<dataset>, wait for it "
                                 "to end instead of exiting 2")], False),
    "verbose": (Annotated[bool, Opt("--verbose", "-v", help="FFmpeg's and PySceneDetect's messages on stderr "
                                    "(else they go to ROOT/<dataset>/report/curate.log)")], False),
}
EXEC = {
    "executor": (Annotated[str, Opt("--executor", help="where per-video work runs: local (process pool, --jobs) "
                                    "or ray (one task per video; needs pip install 'kbr\\[ray]')")], "local"),
    "ray_address": (Annotated[str | None, Opt("--ray-address", help="Ray: connect to this cluster (e.g. auto, "
                                              "ray://head:10001); default: start a local instance")], None),
    "ray_cpus": (Annotated[int | None, ROpt("--ray-cpus", lo=1, help="Ray: CPUs of the local instance "
                                           "(default: all)")], None),
    "worker_retries": (Annotated[int, Opt("--worker-retries", **bounds("--worker-retries"),
                                          help="re-runs of a video whose worker process died (killed, out of "
                                          "memory)")], 3),
    "ray_resources": (Annotated[list[str] | None, Opt("--ray-resources", help="Ray: per-stage request, e.g. "
                                                      "intrinsics:cpus=8,memory_gb=16,gpus=1 (stages: download, "
                                                      "shots, frames, intrinsics)")], None),
}
FRAMES = {
    "trim_s": (Annotated[float | None, Opt("--trim-s", help="SlowTV: trim at both ends, s (default 300); "
                                           "rows with their own trim_start_s/trim_end_s keep them")], None),
    "trim_start_s": (Annotated[float | None, Opt("--trim-start-s", help="SlowTV: trim at the start, s "
                                                 "(default: --trim-s)")], None),
    "trim_end_s": (Annotated[float | None, Opt("--trim-end-s", help="SlowTV: trim at the end, s "
                                               "(default: --trim-s)")], None),
    "fps": (Annotated[float, ROpt("--fps", lo=0.001, help="sampling grid rate")], 10.0),
    "keep": (Annotated[int, Opt("--keep", **bounds("--keep"), help="SlowTV: consecutive grid frames kept ...")], 100),
    "every": (Annotated[int, Opt("--every", **bounds("--every"), help="... out of every this many")], 250),
    "image_format": (Annotated[str, Opt("--image-format", help="jpg or png")], "jpg"),
    "jpeg_quality": (Annotated[int, Opt("--jpeg-quality", **bounds("--jpeg-quality"))], 95),
    "val_frac": (Annotated[float, Opt("--val-frac", **bounds("--val-frac"),
                                      help="SlowTV: share of each video's kept frames on the train side of its "
                                      "split point (val after it, --split-gap between)")], 0.9),
    "split_gap": (Annotated[int, Opt("--split-gap", **bounds("--split-gap"),
                                     help="SlowTV: gap frames each side of the split")], 100),
    "shot_train_frac": (Annotated[float, Opt("--shot-train-frac", **bounds("--shot-train-frac"),
                                             help="CribsTV: share of each video's kept shots that train")], 0.95),
    "no_seek": (Annotated[bool, Opt("--no-seek", help="decode every frame instead of seeking past gaps")], False),
}
SHOTS = {
    "detector": (Annotated[str, Opt("--detector", help="CribsTV: adaptive or content")], "adaptive"),
    "threshold": (Annotated[float | None, Opt("--threshold", **bounds("--threshold"),
                                              help="detector threshold (its default if unset)")], None),
    "detect_width": (Annotated[int, Opt("--detect-width", **bounds("--detect-width"),
                                        help="detect on frames ~this wide")], 320),
    "shot_margin_s": (Annotated[float, Opt("--shot-margin-s", **bounds("--shot-margin-s"),
                                           help="no frame this close to a cut")], 0.1),
    "min_shot_s": (Annotated[float, Opt("--min-shot-s", **bounds("--min-shot-s"),
                                        help="shorter shots are rejected as short")], 1.0),
    "static_px": (Annotated[float, Opt("--static-px", **bounds("--static-px"),
                                       help="static below this motion (px/0.1 s @320)")], 0.3),
    "zoom_ratio": (Annotated[float, Opt("--zoom-ratio", **bounds("--zoom-ratio"),
                                        help="zoom above this zoom share")], 0.6),
    "blur_var": (Annotated[float, Opt("--blur-var", **bounds("--blur-var"),
                                      help="blur below this Laplacian variance @320")], 20.0),
    "rejects": (Annotated[Path | None, Opt("--rejects", help="video_id,scene,reason CSV of manual rejects "
                                           "(default: <manifest stem>_rejects.csv beside the manifest)")], None),
}
COLMAP = {
    "colmap": (Annotated[bool, Opt("--colmap", help="also estimate each video's intrinsics with COLMAP")], False),
    "colmap_frames": (Annotated[int, Opt("--colmap-frames", **bounds("--colmap-frames"),
                                         help="consecutive kept frames per reconstruction")], 200),
    "keep_workspace": (Annotated[bool, Opt("--keep-workspace", help="keep COLMAP's workspace under "
                                           "<dataset>/colmap/<video_id>/")], False),
}
FORCE = {
    "force": (Annotated[bool, Opt("--force", help="re-extract the videos whose frames were made with other frame "
                                  "options (their images are deleted first); without it such a run exits 2")], False),
}
DOWNLOAD = {
    "fmt": (Annotated[str, Opt("--format", help="yt-dlp format selector")], FORMAT),
    "retries": (Annotated[int, ROpt("--retries", lo=0, help="extra attempts for transient failures")], 2),
    "backoff_s": (Annotated[float, ROpt("--backoff-s", lo=0, help="first backoff, doubled per attempt")], 10.0),
    "long_backoff_s": (Annotated[float, ROpt("--long-backoff-s", lo=0, help="first backoff after a rate limit "
                                            "or bot check")], 600.0),
    "retry_failed": (Annotated[bool, Opt("--retry-failed", help="also retry permanent failures")], False),
    "sleep_interval": (Annotated[float | None, ROpt("--sleep-interval", lo=0, help="yt-dlp: sleep before each "
                                                   "download")], None),
    "max_sleep_interval": (Annotated[float | None, ROpt("--max-sleep-interval", lo=0)], None),
    "limit_rate": (Annotated[str | None, Opt("--limit-rate", help="yt-dlp: max bytes/s, e.g. 4M")], None),
    "socket_timeout": (Annotated[float, ROpt("--socket-timeout", lo=1)], 30.0),
    "cookies": (Annotated[str | None, Opt("--cookies", help="yt-dlp: Netscape cookies file")], None),
    "cookies_from_browser": (Annotated[str | None, Opt("--cookies-from-browser", help="yt-dlp: BROWSER[:PROFILE]")],
                             None),
    "proxy": (Annotated[str | None, Opt("--proxy", help="yt-dlp: proxy URL")], None),
    "extractor_args": (Annotated[list[str] | None, Opt("--extractor-args", help="yt-dlp: KEY:ARG=VAL;ARG=VAL")],
                       None),
    "videos_per_hour": (Annotated[float, ROpt("--videos-per-hour", lo=0, help="download starts per hour across "
                                             "all workers (0: unlimited)")], 0.0),
    "download_burst": (Annotated[int, ROpt("--download-burst", lo=1, help="starts allowed at once after an idle "
                                          "spell")], 1),
    "max_downloads": (Annotated[int, ROpt("--max-concurrent-downloads", lo=0, help="downloads at once across all "
                                         "workers (0: unlimited)")], 4),
}


def _with(*groups: dict):
    """Give a command the options of `groups` (after its MANIFEST argument); it receives them as `opts`."""

    def wrap(fn):
        @functools.wraps(fn)
        def command(ctx: typer.Context, manifest: Path, **opts):
            src = {n: ctx.get_parameter_source(n) for n in opts}  # what the user typed (`curate.curated`)
            return fn(manifest, {**opts, "_given": frozenset(n for n in src if src[n].name == "COMMANDLINE")})

        params = [inspect.Parameter("ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context),
                  inspect.Parameter("manifest", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                    annotation=Annotated[Path, typer.Argument(help="manifest CSV; its file stem "
                                                                              "names the dataset")])]
        for group in groups:
            params += [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=ann, default=default)
                       for name, (ann, default) in group.items()]
        command.__signature__ = inspect.Signature(params)
        return command

    return wrap


def _fail(msg: str) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(2)


def _load(manifest: Path, files: bool = False) -> list:
    try:
        rows = read_manifest(manifest)
        return check_files(rows, manifest) if files else rows  # validate: a missing file would be a failed row
    except ManifestError as e:
        for line in e.problems:
            typer.echo(f"error: {line}", err=True)
        raise typer.Exit(2) from None


def _download_options(o: dict) -> DownloadOptions:
    ext = tuple(o.get("extractor_args") or ())
    try:
        parse_extractor_args(ext)
    except ValueError as e:
        raise _fail(str(e)) from None
    d = DownloadOptions()
    return DownloadOptions(format=o.get("fmt", d.format), retries=o.get("retries", d.retries),
                           backoff_s=o.get("backoff_s", d.backoff_s),
                           long_backoff_s=o.get("long_backoff_s", d.long_backoff_s),
                           retry_failed=o.get("retry_failed", False), sleep_interval=o.get("sleep_interval"),
                           max_sleep_interval=o.get("max_sleep_interval"), limit_rate=o.get("limit_rate"),
                           socket_timeout=o.get("socket_timeout", d.socket_timeout), cookies=o.get("cookies"),
                           cookies_from_browser=o.get("cookies_from_browser"), proxy=o.get("proxy"),
                           extractor_args=ext, limits=Limits(videos_per_hour=o.get("videos_per_hour", 0.0),
                                                             burst=o.get("download_burst", 1),
                                                             concurrent=o.get("max_downloads", 4)))


def _ray_options(o: dict) -> RayOptions:
    try:
        resources = parse_resources(tuple(o["ray_resources"] or ()))
    except ValueError as e:
        raise _fail(str(e)) from None
    return RayOptions(address=o["ray_address"], num_cpus=o["ray_cpus"], resources=resources)


def _option(name: str) -> str:
    """The command-line spelling of option `name` (``trim_s`` -> ``--trim-s``, ``fmt`` -> ``--format``)."""
    for group in (BASE, EXEC, FRAMES, SHOTS, COLMAP, DOWNLOAD):
        if name in group:
            info = group[name][0].__metadata__[0]
            decls = [d for d in (info.default, *(info.param_decls or ())) if isinstance(d, str) and d[:2] == "--"]
            if decls:
                return decls[0]
    return "--" + name.replace("_", "-")


def _check_numbers(o: dict) -> None:
    """Refuse trims that are not finite seconds >= 0, and any number that is inf or NaN.

    Checked before the trims are resolved, so the message names the option given; the parser's ranges let
    inf through.
    """
    for name in ("trim_s", "trim_start_s", "trim_end_s"):
        if o[name] is not None and not (math.isfinite(o[name]) and o[name] >= 0):
            raise _fail(f"{_option(name)} {o[name]}: must be a finite number of seconds >= 0")
    for name, value in o.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise _fail(f"{_option(name)} {value}: must be a finite number")


def _writable(cfg) -> None:
    """Create ``ROOT/<dataset>`` and check that files can be written there; exit 2 naming --root otherwise."""
    import tempfile

    try:
        cfg.data_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=cfg.data_dir, prefix=".tmp-probe-"):
            pass
    except OSError as e:
        raise _fail(f"--root {cfg.root}: cannot write there ({e.strerror or e})") from None


def _exit_status(rows: list, cfg, stages: tuple[str, ...], s: dict) -> int:
    """0 when every row is ``ok``, else 1; a download-only run counts the downloads (frames come later)."""
    if stages != ("download",) or s.get("index_error"):  # (the index not written: a full disk)
        return 0 if s["videos"]["ok"] == s["videos"]["total"] and not s.get("index_error") else 1
    from kbr.curate.pipeline import console
    from kbr.curate.status import OK
    from kbr.curate.util import read_json

    ok = sum((read_json(cfg.videos_dir / f"{r.video_id}.json") or {}).get("status") == OK for r in rows)
    console.print(f"downloads: {ok}/{len(rows)} ok")
    return 0 if ok == len(rows) else 1


def _config(manifest: Path, o: dict, rows=()):
    """Parse every option group into a CurateConfig (defaults for groups a command does not take).

    Only parsing happens here; `CurateConfig` checks the values itself.
    """
    from kbr.curate.config import DEFAULT_TRIM_S, ConfigError, CurateConfig, default_kind, fps_text
    from kbr.curate.curated import not_given
    from kbr.curate.intrinsics.plan import IntrinsicsParams
    from kbr.curate.shots.detect import DetectParams, Thresholds

    o = {**{k: v for g in (BASE, EXEC, FRAMES, SHOTS, COLMAP, FORCE) for k, (_, v) in g.items()}, **o}
    o = not_given(o, manifest, rows, lambda note: typer.echo(note, err=True))  # options not typed: as curated
    _check_numbers(o)
    trim = o["trim_s"] if o["trim_s"] is not None else DEFAULT_TRIM_S
    start = o["trim_start_s"] if o["trim_start_s"] is not None else trim
    end = o["trim_end_s"] if o["trim_end_s"] is not None else trim
    rejects = o["rejects"] or manifest.with_name(f"{manifest.stem}_rejects.csv")
    try:
        return CurateConfig(
            root=o["root"], dataset=manifest.stem, kind=o["kind"] or default_kind(manifest), jobs=o["jobs"],
            fps=fps_text(o["fps"]), keep=o["keep"], every=o["every"], trim_start_s=start, trim_end_s=end,
            image_format=o["image_format"], jpeg_quality=o["jpeg_quality"], val_frac=o["val_frac"],
            split_gap=o["split_gap"], seek=not o["no_seek"], download=_download_options(o),
            detect=DetectParams(detector=o["detector"], threshold=o["threshold"], detect_width=o["detect_width"],
                                margin_s=o["shot_margin_s"]),
            thresholds=Thresholds(min_shot_s=o["min_shot_s"], static_px=o["static_px"], zoom_ratio=o["zoom_ratio"],
                                  blur_var=o["blur_var"]),
            rejects=rejects if o["rejects"] or rejects.is_file() else None, shot_train_frac=o["shot_train_frac"],
            intrinsics=IntrinsicsParams(n_frames=o["colmap_frames"], min_frames=min(30, o["colmap_frames"])),
            keep_workspace=o["keep_workspace"], executor=o["executor"], ray=_ray_options(o),
            worker_retries=o["worker_retries"], force=o["force"], wait=o["wait"], verbose=o["verbose"])
    except ConfigError as e:
        raise _fail(str(e)) from None


def _run(manifest: Path, opts: dict, stages: tuple[str, ...]) -> None:
    from kbr.curate.executor import ExecutorError
    from kbr.curate.pipeline import OptionsChanged, console, run
    from kbr.curate.report import print_summary
    from kbr.curate.util import LockError

    rows = _load(manifest)
    cfg = _config(manifest, opts, rows)
    _writable(cfg)
    outcome: dict = {}
    try:
        run(rows, cfg, stages, outcome)
    except OptionsChanged as e:  # nothing was deleted: the user chooses (--force, the old options, another root)
        for line in e.lines:
            typer.echo(f"error: {line}", err=True)
        raise typer.Exit(2) from None
    except LockError as e:
        raise _fail(str(e)) from None
    except ManifestError as e:  # the rejects file
        for line in e.problems:
            typer.echo(f"error: {line}", err=True)
        raise typer.Exit(2) from None
    except ExecutorError as e:
        raise _fail(str(e)) from None
    s = outcome["stats"]  # report/stats.json, written by `run` while it held the dataset's lock
    print_summary(s, cfg.dataset, console, kind=cfg.kind, split_gap=cfg.split_gap)
    raise typer.Exit(_exit_status(rows, cfg, stages, s))


@app.command("all")
@_with(BASE, EXEC, FRAMES, FORCE, SHOTS, COLMAP, DOWNLOAD)
def all_(manifest: Path, opts: dict) -> None:
    """Download -> shots (CribsTV) -> frames -> intrinsics (with --colmap) -> index: ROOT/<dataset>/index/*.parquet."""
    _run(manifest, opts, ("download", "shots", "frames") + (("intrinsics",) if opts["colmap"] else ()))


@app.command()
@_with(BASE, EXEC, DOWNLOAD)
def download(manifest: Path, opts: dict) -> None:
    """Download (or verify local files) only, then refresh the index."""
    _run(manifest, opts, ("download",))


@app.command()
@_with(BASE, EXEC, FRAMES, SHOTS)
def shots(manifest: Path, opts: dict) -> None:
    """CribsTV: detect and measure the shots of every downloaded video, then refresh the index."""
    _run(manifest, opts, ("shots",))


@app.command()
@_with(BASE, EXEC, FRAMES, FORCE, SHOTS)
def frames(manifest: Path, opts: dict) -> None:
    """Extract frames of every downloaded video, then refresh the index."""
    _run(manifest, opts, ("frames",))


@app.command()
@_with(BASE, EXEC, FRAMES, SHOTS, COLMAP)
def intrinsics(manifest: Path, opts: dict) -> None:
    """Estimate each extracted video's camera intrinsics with COLMAP (pycolmap), then refresh the index.

    A video without an accepted reconstruction keeps the dataset's default K (k_source=default) or none.
    """
    _run(manifest, opts, ("intrinsics",))


@app.command()
@_with(BASE, FRAMES, SHOTS)
def index(manifest: Path, opts: dict) -> None:
    """Rebuild the Parquet indexes from what the other stages committed (frame options must match)."""
    _run(manifest, opts, ())


@app.command()
def verify(data: Annotated[Path, typer.Argument(help="ROOT/<dataset>: a curated dataset")],
           repair: Annotated[bool, Opt("--repair", help="re-extract damaged videos whose source is good")] = False,
           jobs: Annotated[int, ROpt("--jobs", "-j", help="threads decoding images")] = 2) -> None:
    """Decode every stored image; mark the videos whose images fail (exit 1; --repair re-extracts them)."""
    from kbr.curate.verify import run

    lines, code = run(data, repair, jobs)
    typer.echo("\n".join(lines), err=code == 2)
    raise typer.Exit(code)


@app.command()
def validate(manifest: Annotated[Path, typer.Argument(help="manifest CSV")]) -> None:
    """Check a manifest (and that its local files are there); print its row count per category."""
    rows = _load(manifest, files=True)
    counts = {k: sum(r.category == k for r in rows) for k in sorted({r.category for r in rows})}
    typer.echo(f"{manifest}: {len(rows)} rows ok (" + ", ".join(f"{k} {v}" for k, v in counts.items()) + ")")


# -- the authors' split files (curate/splits.py) ------------------------------------------------------------------
DATA = Annotated[Path, typer.Argument(help="ROOT/<dataset>: a curated dataset")]


@app.command("export-splits")
def export_splits(data: DATA, out: Annotated[Path, Opt("--out", help="folder for the split files")],
                  force: Annotated[bool, Opt("--force", help="replace split files already in --out")] = False) -> None:
    """Write the index's split as the authors' files: SlowTV all/ + one folder per category, '<seq> <stem>' lines."""
    from kbr.curate.splits import main

    raise typer.Exit(main("export", data, out, force))


@app.command("check-splits")
def check_splits(data: DATA, published: Annotated[Path, typer.Argument(help="the published split folder")],
                 out: Annotated[Path | None, Opt("--out", help="write the report here (JSON)")] = None) -> None:
    """Compare the index's split with a published one per video; exit 0 when all are identical, else 1."""
    from kbr.curate.splits import main

    raise typer.Exit(main("check", data, published, out))
