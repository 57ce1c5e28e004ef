"""The Mannequin Challenge in the layout the authors' devkit reads, indexed with their split files.

Layout (``SRC``; jspenmar/slowtv_monodepth ``src/devkits/mannequin.py``)::

    <mode>/<seq>/<frame:05>.jpg        mode: train, val (test)
    <mode>/<seq>/calibration.txt       per image: crop bounds, fx fy cx cy (pixels), R, t

``calibration.txt``: a line ``n_images offset``, then 6 lines per image ``offset + i``: ``y_min y_max x_min x_max``,
``fx fy cx cy``, three rows of R and t. As the authors' loader reads it, K is given at the size
``(y_max - y_min + 1, x_max - x_min + 1)``; it is scaled to each image's stored size.

Split files (``--splits``; ``api/data/splits/MannequinChallenge/splits/``): ``train_files.txt`` (required),
``val_files.txt``, ``test_files.txt``, lines ``<seq> <frame>``; a split's clips are read from ``SRC/<mode>/``.
One video per listed clip and mode, holding every image of its folder (unlisted ones are ``gap``: supports only).

The published split is imported as it ships. A mode is a folder, so a clip id listed under two modes is two clips
(the authors' train and test files both list ``5a8068772287daea``): the first mode's keeps the id, another's is
``<seq>_<mode>``. A clip folder holding one image can never be a target (a target needs a neighbour each side; the
authors' loader draws another item), so it is skipped. Both are reported in the summary, and nothing stops.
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


def collect(src: Path, splits: Path) -> tuple[list[Video], list[Frame], int, int, list[str]]:
    """The clips the split files name: videos, frames, lines naming a frame twice, frames without K, notes.

    The notes (one line each) say what was imported otherwise than listed, or skipped: a clip id listed under
    two modes (two clips) and the clips skipped for holding a single image, with the split lines that named them.

    Raises:
        ImportInputError: a wrong ``SRC`` or ``--splits``, a bad split line, or a clip folder, calibration or listed
            image that is missing.
    """
    src = folder(src, "SRC")
    listed: dict[tuple, tuple[str, str]] = {}
    first_line: dict[tuple[str, str], str] = {}  # (mode, seq): the first split line naming it
    twice = 0
    for split, rows in read_splits(splits, 2).items():
        for path, i, (seq, frame) in rows:
            where = f"{path}:{i}"
            if "/" in seq or seq in (".", ".."):
                raise ImportInputError(f"{where}: {seq!r}: a clip name expected")
            first_line.setdefault((split, seq), where)
            key = (split, seq, frame_number(frame, where))
            twice += key in listed
            assign(listed, key, split, where)
    by_clip: dict[tuple[str, str], dict[int, tuple[str, str]]] = {}
    for (mode, seq, n), value in listed.items():
        by_clip.setdefault((mode, seq), {})[n] = value
    modes_of: dict[str, list[str]] = {}
    for mode, seq in sorted(by_clip, key=lambda c: (c[1], PRECEDENCE_MODES.index(c[0]))):
        modes_of.setdefault(seq, []).append(mode)
    videos, frames, no_K, notes, single = [], [], 0, [], []
    for seq, modes in sorted(modes_of.items()):
        if len(modes) > 1:
            lines = ", ".join(Path(first_line[(m, seq)]).name for m in modes)
            notes.append(f"clip {seq} is listed under {' and '.join(modes)} ({lines}): a mode is its own folder, so "
                         f"it is {len(modes)} clips, " + ", ".join(f"{m}/{seq} as {_video_id(seq, m, modes)}"
                                                                  for m in modes))
        for mode in modes:
            clip = src / mode / seq
            where = first_line[(mode, seq)]
            if not clip.is_dir():
                raise ImportInputError(f"{clip}: no such folder ({where} names it)")
            on_disk = {int(m.group(1)): p for p in clip.iterdir() if (m := IMAGE.fullmatch(p.name))}
            for n, (_, line) in sorted(by_clip[(mode, seq)].items()):
                if n not in on_disk:
                    raise ImportInputError(f"{line}: {clip / f'{n:05d}.jpg'}: no such image")
            if len(on_disk) < 2:  # never a target: the authors' loader draws another item
                single.append((clip, len(by_clip[(mode, seq)]), where))
                continue
            calib = read_calibration(clip / CALIB)
            vid = _video_id(seq, mode, modes)
            videos.append(Video(vid, f"{mode}/{seq}", clip, "mannequin", mode, None, "jpeg"))
            for n, p in sorted(on_disk.items()):
                K, K_hw = calib.get(n, (None, None))
                no_K += K is None
                frames.append(Frame(vid, n, p, by_clip[(mode, seq)].get(n, ("gap", ""))[0], K, K_hw))
    if single:
        n_lines = sum(n for _, n, _ in single)
        shown = ", ".join(f"{c.parent.name}/{c.name}" for c, _, _ in single[:3]) + (", ..." if len(single) > 3 else "")
        notes.append(f"skipped {len(single)} clip{'s' if len(single) > 1 else ''} holding one image ({n_lines} split "
                     f"line{'s' if n_lines > 1 else ''}; a target needs a neighbour on each side, the authors' loader "
                     f"draws another item): {shown}")
    return videos, frames, twice, no_K, notes


PRECEDENCE_MODES = ("train", "val", "test")  # which mode of a clip id listed under several keeps the id


def _video_id(seq: str, mode: str, modes: list[str]) -> str:
    return seq if mode == modes[0] else f"{seq}_{mode}"


def import_mannequin(src: Path, splits: Path, root: Path, dataset: str = "mannequin", **options) -> dict:
    """Index the Mannequin Challenge for training: ``ROOT/<dataset>/index/{frames,videos}.parquet``.

    Args:
        src: the dataset in the devkit's layout.
        splits: the folder of the split files.
        root: the data root.
        dataset: the dataset's folder name under `root`.
        **options: :func:`curate.imports.common.index_images`'s ``jobs``, ``transcode``, ``jpeg_quality``, ``wait``.

    Returns:
        :func:`~curate.imports.common.index_images`'s summary, with ``twice`` (split lines naming a frame again),
        ``no_K`` (images the calibration does not cover: indexed without K) and ``notes`` (what :func:`collect`
        imported otherwise or skipped, and why; also in ``index/config.json``).
    """
    videos, frames, twice, no_K, notes = collect(Path(src), Path(splits))
    if not videos:
        raise ImportInputError(f"--splits {splits}: every listed clip was skipped ({notes[-1]}): nothing to import")
    settings = {"kind": "mannequin", "source": str(Path(src).resolve()), "splits": str(Path(splits).resolve()),
                "notes": notes}
    return {**index_images(root, dataset, videos, frames, settings, **options), "twice": twice, "no_K": no_K,
            "notes": notes}
