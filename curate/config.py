"""One curate run's settings: `CurateConfig`, which checks itself, and the per-video parameters it derives.

The CLI only parses options into a `CurateConfig`; every rule about which values make sense lives here, so
a config built from Python is held to the same rules. An invalid value raises `ConfigError` with a one-line
message naming the option.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from kbr.curate.download.fetch import DownloadOptions, parse_rate
from kbr.curate.executor import EXECUTORS, RayOptions
from kbr.curate.intrinsics.plan import IntrinsicsParams
from kbr.curate.manifest import SAFE_NAME, ManifestRow
from kbr.curate.runlog import LOG_NAME
from kbr.curate.shots.detect import DETECTORS, DetectParams, ShotTask, Thresholds
from kbr.curate.util import redact_url

if TYPE_CHECKING:
    from kbr.curate.frames import FrameParams

KINDS = ("slowtv", "cribstv")
IMPORT_KINDS = ("kitti", "mannequin")  # `kbr curate import`: image folders, never a manifest
IMAGE_FORMATS = ("jpg", "png")
DEFAULT_TRIM_S = 300.0  # SlowTV: 5 min trimmed at each end (the authors' curation)


MAX_FPS = 1000.0  # a sampling grid faster than any camera: the grid of a long video would not fit in memory


class ConfigError(ValueError):
    """A setting of the run is invalid; the message is one line naming the option."""


def check_root(text: str | Path) -> Path:
    """``--root`` as a path; raises `ConfigError` for an empty one ('' would mean the current folder) or a NUL."""
    if isinstance(text, Path):
        return text
    text = str(text)
    if not text.strip():
        raise ConfigError("--root '': give a folder (use --root . for the current one)")
    if "\0" in text:
        raise ConfigError(f"--root {text!r}: holds a NUL character")
    return Path(text)


def default_kind(manifest: Path) -> str:
    """``cribstv`` when the manifest's file name starts with 'cribstv', else ``slowtv``."""
    return "cribstv" if Path(manifest).stem.lower().startswith("cribstv") else "slowtv"


def fps_text(fps: float) -> str:
    """The sampling rate as stored in keys and config: ``"10"`` for 10.0, ``"7.5"`` otherwise."""
    return str(int(fps)) if float(fps).is_integer() else str(fps)


# (option, attribute path, lowest, highest): checked by CurateConfig and given to the CLI's options (`bounds`);
# fields without an option are named as the attribute
_RANGES = (
    ("--jobs", "jobs", 1, None), ("--keep", "keep", 1, None), ("--every", "every", 1, None),
    ("--jpeg-quality", "jpeg_quality", 1, 100), ("--val-frac", "val_frac", 0, 1), ("--split-gap", "split_gap", 0, None),
    ("--shot-train-frac", "shot_train_frac", 0, 1), ("--worker-retries", "worker_retries", 0, None),
    ("min_seek_gap_s", "min_seek_gap_s", 0, None), ("encode_threads", "encode_threads", 1, None),
    ("--detect-width", "detect.detect_width", 32, None), ("--shot-margin-s", "detect.margin_s", 0, None),
    ("--threshold", "detect.threshold", 0, None), ("--min-shot-s", "thresholds.min_shot_s", 0, None),
    ("--static-px", "thresholds.static_px", 0, None), ("--zoom-ratio", "thresholds.zoom_ratio", 0, 1),
    ("--blur-var", "thresholds.blur_var", 0, None), ("--colmap-frames", "intrinsics.n_frames", 10, None),
)


def bounds(option: str, lo=None, hi=None) -> dict:
    """A typer ``callback`` checking a CLI option's range, one line when out of it (exit 2; typer's min/max: a box).

    The range is `_RANGES`' (so the CLI and `CurateConfig.check` share one table), else `lo`/`hi`.
    """
    lo, hi = next(((a, b) for opt, _, a, b in _RANGES if opt == option), (lo, hi))

    def check(value):
        try:
            _check_range(option, value, lo, hi)
        except ConfigError as e:
            import typer

            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        return value

    return {"callback": check}


def option(*decls: str, lo=None, hi=None, **kw):
    """``typer.Option(*decls, **kw)`` whose range (`bounds`: `_RANGES`, else `lo`/`hi`) is checked in one line."""
    import typer

    return typer.Option(*decls, **bounds(decls[0], lo, hi), **kw)


ROpt = option  # (the CLI's short name)


def _check_range(option: str, value, lo, hi) -> None:
    """Raise `ConfigError` unless ``value`` is None or a finite number in [lo, hi]."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{option} {value!r}: must be a finite number")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        bound = f"between {lo} and {hi}" if hi is not None else f">= {lo}"
        raise ConfigError(f"{option} {value}: must be {bound}")


@dataclass(frozen=True)
class CurateConfig:
    """A whole curate run; saved resolved beside the index as ``index/config.json``.

    Raises:
        ConfigError: on construction, when a value is out of its range or not one of its choices.
    """

    root: Path = Path("data")
    dataset: str = "slowtv"
    kind: str = "slowtv"  # or "cribstv": shots instead of trim + 100-of-250
    jobs: int = 1
    fps: str = "10"
    keep: int = 100
    every: int = 250
    trim_start_s: float = DEFAULT_TRIM_S  # rows with their own trim_start_s / trim_end_s keep them
    trim_end_s: float = DEFAULT_TRIM_S
    image_format: str = "jpg"
    jpeg_quality: int = 95
    val_frac: float = 0.9
    split_gap: int = 100
    seek: bool = True
    min_seek_gap_s: float = 5.0
    encode_threads: int = 2
    download: DownloadOptions = field(default_factory=DownloadOptions)
    detect: DetectParams = field(default_factory=DetectParams)
    thresholds: Thresholds = field(default_factory=Thresholds)
    rejects: Path | None = None
    shot_train_frac: float = 0.95
    intrinsics: IntrinsicsParams = field(default_factory=IntrinsicsParams)
    keep_workspace: bool = False
    executor: str = "local"  # or "ray" (`curate.executor`); jobs applies to local only
    worker_retries: int = 3  # re-runs of a video whose worker process died
    ray: RayOptions = field(default_factory=RayOptions)
    force: bool = False  # frames made with other options may be deleted and re-extracted (else: refused)
    wait: bool = False  # another run holds the dataset's lock: wait for it (else: refused)
    verbose: bool = False  # -v: the decoding libraries' messages on stderr, not (only) in report/curate.log

    def __post_init__(self) -> None:
        """Check every value; the first problem raises `ConfigError`."""
        object.__setattr__(self, "root", check_root(self.root))  # also takes text
        for option, path, lo, hi in _RANGES:
            value = self
            for part in path.split("."):
                value = getattr(value, part)
            _check_range(option, value, lo, hi)
        if self.kind in IMPORT_KINDS:  # read back from an import's index: a manifest run would replace it
            raise ConfigError(f"{self.data_dir} holds a {self.kind} import (`kbr curate import {self.kind}`): a "
                              "manifest curated there would replace its index; use another --root or manifest name")
        if self.kind not in KINDS:
            raise ConfigError(f"--kind {self.kind!r}: choose {' or '.join(KINDS)}")
        if self.image_format not in IMAGE_FORMATS:
            raise ConfigError(f"--image-format {self.image_format!r}: choose {' or '.join(IMAGE_FORMATS)}")
        if self.keep > self.every:
            raise ConfigError(f"--keep {self.keep} is larger than --every {self.every}")
        if self.detect.detector not in DETECTORS:
            raise ConfigError(f"--detector {self.detect.detector!r}: choose {' or '.join(DETECTORS)}")
        if self.executor not in EXECUTORS:
            raise ConfigError(f"--executor {self.executor!r}: choose {' or '.join(EXECUTORS)}")
        try:
            fps = float(self.fps)
        except ValueError:
            fps = math.nan
        if not (math.isfinite(fps) and fps > 0):
            raise ConfigError(f"--fps {self.fps!r}: must be a positive number")
        if fps > MAX_FPS:
            raise ConfigError(f"--fps {self.fps}: must be at most {MAX_FPS:g} (frames a second on the sampling grid)")
        if self.rejects is not None and not Path(self.rejects).is_file():
            raise ConfigError(f"--rejects {self.rejects}: no such file")
        for option, name in (("--trim-start-s", "trim_start_s"), ("--trim-end-s", "trim_end_s")):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and
                                                                                      value >= 0):
                raise ConfigError(f"{option} {value}: must be a finite number of seconds >= 0")
            object.__setattr__(self, name, float(value) + 0.0)  # -0 and 0 (and 2 and 2.0) are one trim
        if not SAFE_NAME.match(self.dataset):
            raise ConfigError(f"dataset name {self.dataset!r} (the manifest's file stem) is not a safe folder name "
                              "(1-64 of A-Z a-z 0-9 . _ -, not starting with '.')")
        if Path(self.root).exists() and not Path(self.root).is_dir():
            raise ConfigError(f"--root {self.root}: is a file, not a folder")
        try:
            parse_rate(self.download.limit_rate)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.download.cookies is not None and not Path(self.download.cookies).is_file():
            raise ConfigError(f"--cookies {self.download.cookies}: no such file")

    @property
    def data_dir(self) -> Path:
        """``ROOT/<dataset>``: everything this run writes."""
        return self.root / self.dataset

    @property
    def videos_dir(self) -> Path:
        """Where downloads and their records live."""
        return self.data_dir / "videos"

    @property
    def contact_dir(self) -> Path:
        """CribsTV: the contact sheets for review."""
        return self.data_dir / "report" / "contact"

    @property
    def log_path(self) -> Path:
        """The run's log file (``report/curate.log``): what PySceneDetect and FFmpeg say (`curate.runlog`)."""
        return self.data_dir / "report" / LOG_NAME

    def frame_params(self, row: ManifestRow, sha256: str, shots: tuple = ()) -> FrameParams:
        """The frame-stage parameters of one row (its own trims win over the run's)."""
        from kbr.curate.frames import FrameParams  # (here: the frame stage's pyarrow and PyAV cost `--help` ~0.5 s)

        common = {"fps": str(self.fps), "image_format": self.image_format, "jpeg_quality": self.jpeg_quality,
                  "source_sha256": sha256}
        if self.kind == "cribstv":
            return FrameParams(kind="cribstv", trim_start_s="0", trim_end_s="0", keep=1, every=1, shots=shots,
                               shot_margin_s=self.detect.margin_s, **common)
        start = self.trim_start_s if row.trim_start_s is None else row.trim_start_s
        end = self.trim_end_s if row.trim_end_s is None else row.trim_end_s
        return FrameParams(keep=self.keep, every=self.every, trim_start_s=str(start), trim_end_s=str(end), **common)

    def frame_options(self, row: ManifestRow) -> dict[str, str]:
        """The options that decide one row's images, by name, as text (kept in its ``_done.json``).

        For CribsTV also the detector settings and shot thresholds, which decide the kept shots.
        """
        from kbr.curate.frames import params_options

        out = params_options(asdict(self.frame_params(row, "")))
        if self.kind == "cribstv":
            d, t = self.detect, self.thresholds
            out.update({"detector": d.detector, "threshold": str(d.threshold), "detect_width": str(d.detect_width),
                        "min_shot_s": str(t.min_shot_s), "static_px": str(t.static_px),
                        "zoom_ratio": str(t.zoom_ratio), "blur_var": str(t.blur_var)})
        return out

    def shot_task(self, row: ManifestRow, rec: dict) -> ShotTask:
        """The shots-stage task of one downloaded row (`rec`: its download record)."""
        params = replace(self.detect, source_sha256=rec.get("sha256", ""))
        return ShotTask(row.video_id, self.videos_dir / rec["file"], self.data_dir / "scenes" / f"{row.video_id}.json",
                        self.contact_dir / row.video_id, params, self.log_path, self.verbose)

    def to_dict(self) -> dict:
        """The resolved settings as plain JSON types, with the command line that made them."""
        d = asdict(self)
        d["root"] = str(self.root)
        d["argv"] = [redact_url(a) for a in sys.argv]
        if d["download"].get("proxy"):
            d["download"]["proxy"] = redact_url(d["download"]["proxy"])
        return json.loads(json.dumps(d, default=str))
