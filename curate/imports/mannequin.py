"""The Mannequin Challenge in the layout the authors' devkit reads, indexed with their split files.

Layout (``SRC``; jspenmar/slowtv_monodepth ``src/devkits/mannequin.py``)::

    <mode>/<seq>/<frame:05>.jpg        mode: train, val (test)
    <mode>/<seq>/calibration.txt       per image: crop bounds, fx fy cx cy (pixels), R, t

``calibration.txt``: a line ``n_images offset``, then 6 lines per image ``offset + i``: ``y_min y_max x_min x_max``,
``fx fy cx cy``, three rows of R and t. As the authors' loader reads it, K is given at the size
``(y_max - y_min + 1, x_max - x_min + 1)``; it is scaled to each image's stored size.

Split files (``--splits``; ``api/data/splits/MannequinChallenge/splits/``): ``train_files.txt`` (required),
``val_files.txt``, ``test_files.txt``, lines ``<seq> <frame>``; a split's clips are read from ``SRC/<mode>/``.
One video per listed clip, holding every image of its folder (unlisted ones are ``gap``: supports only).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from kbr.curate.imports.common import (
    Frame,
    ImportInputError,
    Video,
    assign,
    check_run,
    folder,
    frame_number,
    index_images,
    read_splits,
)

CALIB = "calibration.txt"
IMAGE = re.compile(r"(\d{5})\.jpg")


def read_calibration(path: Path) -> dict[int, tuple[tuple[float, float, float, float], tuple[int, int]]]:
    """``{frame: ((fx, fy, cx, cy), (height, width) they are given at)}`` of one clip's ``calibration.txt``.

    Raises:
        ImportInputError: no such file, or one that is not in the devkit's format (naming the line).
    """
    if not path.is_file():
        raise ImportInputError(f"{path}: no such calibration file (the devkit's {CALIB}, one per clip)")
    try:
        lines = [(i, line.split()) for i, line in enumerate(path.read_text().splitlines(), 1) if line.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise ImportInputError(f"{path}: cannot read ({e})") from None
    if not lines:
        raise ImportInputError(f"{path}: empty ('n_images offset' expected on the first line)")

    def numbers(k: int, n: int, kind=float) -> list:
        i, fields = lines[k]
        try:
            if len(fields) != n:
                raise ValueError
            values = [kind(v) for v in fields]
            if not all(math.isfinite(v) for v in values):  # nan, inf: would land in the index as K
                raise ValueError
            return values
        except ValueError:
            what = "integers" if kind is int else "numbers (finite)"
            raise ImportInputError(f"{path}:{i}: {n} {what} expected") from None

    n_images, offset = numbers(0, 2, int)
    if len(lines) - 1 != 6 * n_images:
        raise ImportInputError(f"{path}: {n_images} images declared, so {6 * n_images} lines after the first; "
                               f"found {len(lines) - 1}")
    out = {}
    for j in range(n_images):
        y0, y1, x0, x1 = numbers(1 + 6 * j, 4, int)
        fx, fy, cx, cy = numbers(2 + 6 * j, 4)
        for r in range(3, 7):
            numbers(r + 6 * j, 3)
        h, w = y1 - y0 + 1, x1 - x0 + 1
        if h < 1 or w < 1 or fx <= 0 or fy <= 0:
            raise ImportInputError(f"{path}:{lines[1 + 6 * j][0]}: image {offset + j}: bounds or focal lengths <= 0")
        out[offset + j] = ((fx, fy, cx, cy), (h, w))
    return out


def collect(src: Path, splits: Path) -> tuple[list[Video], list[Frame], int, int]:
    """The clips of `src` that the split files name: videos, frames, lines naming a frame twice, frames without K.

    Raises:
        ImportInputError: a wrong ``SRC`` or ``--splits``, a bad split line, a clip folder, calibration or listed
            image that is missing, a clip listed under two modes, or a clip with fewer than two images.
    """
    src = folder(src, "SRC")
    listed: dict[tuple, tuple[str, str]] = {}
    mode_of: dict[str, tuple[str, str]] = {}
    twice = 0
    for split, rows in read_splits(splits, 2).items():
        for path, i, (seq, frame) in rows:
            where = f"{path}:{i}"
            if "/" in seq or seq in (".", ".."):
                raise ImportInputError(f"{where}: {seq!r}: a clip name expected")
            if mode_of.setdefault(seq, (split, where))[0] != split:
                raise ImportInputError(f"{where}: clip {seq} is also listed as {mode_of[seq][0]} "
                                       f"({mode_of[seq][1]}): a clip lives under one mode folder")
            key = (seq, frame_number(frame, where))
            twice += key in listed
            assign(listed, key, split, where)
    by_seq: dict[str, dict[int, tuple[str, str]]] = {}
    for (seq, n), value in listed.items():
        by_seq.setdefault(seq, {})[n] = value
    videos, frames, no_K = [], [], 0
    for seq in sorted(by_seq):
        mode, where = mode_of[seq]
        clip = src / mode / seq
        if not clip.is_dir():
            raise ImportInputError(f"{clip}: no such folder ({where} names it)")
        calib = read_calibration(clip / CALIB)
        on_disk = {int(m.group(1)): p for p in clip.iterdir() if (m := IMAGE.fullmatch(p.name))}
        check_run(len(on_disk), clip)
        for n, (_, line) in sorted(by_seq[seq].items()):
            if n not in on_disk:
                raise ImportInputError(f"{line}: {clip / f'{n:05d}.jpg'}: no such image")
        videos.append(Video(seq, f"{mode}/{seq}", clip, "mannequin", mode, None, "jpeg"))
        for n, p in sorted(on_disk.items()):
            K, K_hw = calib.get(n, (None, None))
            no_K += K is None
            frames.append(Frame(seq, n, p, by_seq[seq].get(n, ("gap", ""))[0], K, K_hw))
    return videos, frames, twice, no_K


def import_mannequin(src: Path, splits: Path, root: Path, dataset: str = "mannequin", **options) -> dict:
    """Index the Mannequin Challenge for training: ``ROOT/<dataset>/index/{frames,videos}.parquet``.

    Args:
        src: the dataset in the devkit's layout.
        splits: the folder of the split files.
        root: the data root.
        dataset: the dataset's folder name under `root`.
        **options: :func:`curate.imports.common.index_images`'s ``jobs``, ``transcode``, ``jpeg_quality``, ``wait``.

    Returns:
        :func:`~curate.imports.common.index_images`'s summary, with ``twice`` (split lines naming a frame again) and
        ``no_K`` (images the calibration does not cover: indexed without K).
    """
    videos, frames, twice, no_K = collect(Path(src), Path(splits))
    settings = {"kind": "mannequin", "source": str(Path(src).resolve()), "splits": str(Path(splits).resolve())}
    return {**index_images(root, dataset, videos, frames, settings, **options), "twice": twice, "no_K": no_K}
