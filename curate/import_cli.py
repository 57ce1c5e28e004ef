"""``kbr curate import kitti|mannequin SRC --splits DIR --root ROOT``: image-folder datasets indexed for training.

Exit status: 0 when every image opened, 1 when some did not (their videos' rows say ``corrupt``; the other frames
are indexed), 2 on bad input before anything is written (a wrong SRC or --splits, a bad split line, a missing
calibration or listed image, a KITTI camera folder with one frame, another run holding ROOT/<dataset>), one line
each. What the Mannequin import skips (a clip holding one image) or imports otherwise (a clip id under two modes is
two clips) is a ``note:`` line of the summary.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer

from kbr.curate.config import bounds

app = typer.Typer(help="Index image-folder datasets (KITTI raw, the Mannequin Challenge) for training, images in "
                  "place.", no_args_is_help=True, add_completion=False)
Opt = typer.Option
SRC = Annotated[Path, typer.Argument(help="the dataset as its archives unpack (see docs/datasets-train.md)")]
SPLITS = Annotated[Path, Opt("--splits", help="folder of the authors' train_files.txt, val_files.txt, test_files.txt")]
ROOT = Annotated[str, Opt("--root", help="data root: the index goes to ROOT/<dataset>/index/")]
JOBS = Annotated[int, Opt("--jobs", "-j", **bounds("--jobs"), help="processes that open (or transcode) the images")]
TRANSCODE = Annotated[str | None, Opt("--transcode", help="jpg: keep a JPEG copy of every image under "
                                      "ROOT/<dataset>/frames/ and index that (see bench/loader_png.py)")]
QUALITY = Annotated[int, Opt("--jpeg-quality", **bounds("--jpeg-quality"), help="--transcode's JPEG quality")]
WAIT = Annotated[bool, Opt("--wait", help="when another run holds ROOT/<dataset>, wait for it instead of exiting 2")]


def _fail(msg: str) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(2)


def _run(kind: str, src: Path, splits: Path, root: str, dataset: str, jobs: int, transcode: str | None,
         quality: int, wait: bool) -> None:
    from kbr.curate.config import ConfigError, check_root
    from kbr.curate.imports.common import ImportInputError
    from kbr.curate.util import LockError

    if transcode not in (None, "jpg"):
        raise _fail(f"--transcode {transcode!r}: jpg is the one choice")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", dataset):
        raise _fail(f"--dataset {dataset!r}: a folder name (letters, digits, _ . -) expected")
    try:
        root_path = check_root(root)
    except ConfigError as e:
        raise _fail(str(e)) from None
    if kind == "kitti":
        from kbr.curate.imports.kitti import import_kitti as run
    else:
        from kbr.curate.imports.mannequin import import_mannequin as run
    try:
        s = run(src, splits, root_path, dataset, jobs=jobs, transcode=transcode, jpeg_quality=quality, wait=wait)
    except (ImportInputError, LockError) as e:
        raise _fail(str(e)) from None
    except OSError as e:  # the root cannot be written
        raise _fail(f"--root {root}: {e.strerror or e}") from None
    split_text = " / ".join(f"{s['splits'].get(k, 0)} {k}" for k in ("train", "val", "test", "gap"))
    typer.echo(f"{dataset}: {s['videos']} videos, {s['frames']} frames ({split_text}) -> {s['index']}")
    if s.get("twice"):
        typer.echo(f"note: {s['twice']} split lines name a frame again (test > val > train decides its split)")
    if s.get("no_K"):
        typer.echo(f"note: {s['no_K']} images are not in their clip's calibration.txt: indexed without K")
    for note in s.get("notes", ()):  # what was imported otherwise than as listed, or skipped, and why
        typer.echo(f"note: {note}")
    if s["bad"]:
        typer.echo(f"{s['bad']} unreadable images left out ({s['corrupt']} videos marked corrupt), first: "
                   f"{s['first_bad']}", err=True)
    raise typer.Exit(1 if s["bad"] else 0)


@app.command()
def kitti(src: SRC, splits: SPLITS, root: ROOT = "data",
          dataset: Annotated[str, Opt("--dataset", help="the dataset's folder under ROOT")] = "kitti",
          jobs: JOBS = 1, transcode: TRANSCODE = None, jpeg_quality: QUALITY = 95, wait: WAIT = False) -> None:
    """KITTI raw sync (<date>/<drive>/image_0{2,3}/data/*.png): one video per drive and camera, K from P_rect."""
    _run("kitti", src, splits, root, dataset, jobs, transcode, jpeg_quality, wait)


@app.command()
def mannequin(src: SRC, splits: SPLITS, root: ROOT = "data",
              dataset: Annotated[str, Opt("--dataset", help="the dataset's folder under ROOT")] = "mannequin",
              jobs: JOBS = 1, transcode: TRANSCODE = None, jpeg_quality: QUALITY = 95, wait: WAIT = False) -> None:
    """The Mannequin Challenge (<mode>/<seq>/<frame:05>.jpg + calibration.txt): one video per clip, K per frame."""
    _run("mannequin", src, splits, root, dataset, jobs, transcode, jpeg_quality, wait)
