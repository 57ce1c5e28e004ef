"""KITTI raw (sync) as the official archives unpack, indexed with the authors' split files.

Layout (``SRC``)::

    <date>/calib_cam_to_cam.txt
    <date>/<drive>/image_02/data/<frame:010>.png      left colour camera  (split side ``l``)
    <date>/<drive>/image_03/data/<frame:010>.png      right colour camera (split side ``r``)

Split files (``--splits``; ``api/data/splits_kitti/eigen_benchmark/`` of jspenmar/monodepth_benchmark, which
jspenmar/slowtv_monodepth reads as ``kitti_raw_sync/splits/eigen_benchmark/``): ``train_files.txt`` (required),
``val_files.txt``, ``test_files.txt``, lines ``<date>/<drive> <frame> <l|r>``.

One video per drive and camera that a split line names, holding every frame of that camera folder: listed frames
carry their split, the others are ``gap`` (supports only); ``test`` frames are never targets nor supports. K per
frame is the rectified camera's ``P_rect_02`` / ``P_rect_03`` (the images of the sync archives are rectified),
given at ``S_rect_0X`` and scaled to each image's stored size (KITTI's sizes differ by date).
"""

from __future__ import annotations

import math
import re
from collections import Counter, defaultdict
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

CAMS = {"l": "image_02", "r": "image_03"}
CALIB = "calib_cam_to_cam.txt"
FPS = 10.0  # KITTI raw sync: ~10 Hz (the Velodyne's rate)
IMAGE = re.compile(r"(\d{10})\.png")


def read_calib(path: Path, cam: str) -> tuple[tuple[float, float, float, float], tuple[int, int]]:
    """``(fx, fy, cx, cy)`` of camera `cam` (``image_02``) from ``P_rect_0X``, and ``(height, width)`` of ``S_rect_0X``.

    Raises:
        ImportInputError: no such file, or no (or a malformed) ``P_rect_0X`` / ``S_rect_0X`` in it.
    """
    if not path.is_file():
        raise ImportInputError(f"{path}: no such calibration file (KITTI raw's {CALIB}, one per date folder)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ImportInputError(f"{path}: cannot read ({e})") from None
    values: dict[str, list[str]] = {}
    for line in text.splitlines():
        key, sep, rest = line.partition(":")
        if sep:
            values[key.strip()] = rest.split()
    n = cam[-2:]
    try:
        P = [float(v) for v in values[f"P_rect_{n}"]]
        S = [float(v) for v in values[f"S_rect_{n}"]]
    except KeyError as e:
        raise ImportInputError(f"{path}: no {e.args[0]} (the rectified camera {cam})") from None
    except ValueError:
        raise ImportInputError(f"{path}: P_rect_{n} / S_rect_{n} hold something that is not a number") from None
    if (len(P) != 12 or len(S) != 2 or not all(map(math.isfinite, P + S)) or min(S) <= 0 or P[0] <= 0
            or P[5] <= 0):
        raise ImportInputError(f"{path}: P_rect_{n} needs 12 finite numbers (fx, fy > 0) and S_rect_{n} 2 sizes > 0")
    return (P[0], P[5], P[2], P[6]), (round(S[1]), round(S[0]))


def collect(src: Path, splits: Path) -> tuple[list[Video], list[Frame], int]:
    """The videos and frames of `src` that the split files of `splits` name; and how many lines listed a frame twice.

    Raises:
        ImportInputError: a wrong ``SRC`` or ``--splits``, a bad split line, a missing calibration, camera folder or
            listed image, or a camera folder with fewer than two images (one line, naming the file).
    """
    src = folder(src, "SRC")
    listed: dict[tuple, tuple[str, str]] = {}
    first: dict[tuple[str, str], str] = {}
    twice = 0
    for split, rows in read_splits(splits, 3).items():
        for path, i, (seq, frame, side) in rows:
            where = f"{path}:{i}"
            if side not in CAMS:
                raise ImportInputError(f"{where}: side {side!r}: l or r expected")
            parts = seq.split("/")
            if len(parts) != 2 or not all(parts) or ".." in parts:
                raise ImportInputError(f"{where}: {seq!r}: <date>/<drive> expected")
            key = (seq, CAMS[side], frame_number(frame, where))
            twice += key in listed
            assign(listed, key, split, where)
            first.setdefault((seq, CAMS[side]), where)
    by_cam: dict[tuple[str, str], dict[int, tuple[str, str]]] = defaultdict(dict)
    for (seq, cam, n), value in listed.items():
        by_cam[(seq, cam)][n] = value
    calibs: dict[tuple[str, str], tuple] = {}
    dates = Counter(seq.split("/")[1] for seq in {seq for seq, _ in by_cam})
    videos, frames = [], []
    for (seq, cam) in sorted(by_cam):
        date, drive = seq.split("/")
        if (date, cam) not in calibs:
            calibs[(date, cam)] = read_calib(src / date / CALIB, cam)
        K, K_hw = calibs[(date, cam)]
        images = src / seq / cam / "data"
        if not images.is_dir():
            raise ImportInputError(f"{images}: no such folder ({first[(seq, cam)]} names it)")
        on_disk = {int(m.group(1)): p for p in images.iterdir() if (m := IMAGE.fullmatch(p.name))}
        check_run(len(on_disk), images)
        for n, (_, where) in sorted(by_cam[(seq, cam)].items()):
            if n not in on_disk:
                raise ImportInputError(f"{where}: {images / f'{n:010d}.png'}: no such image")
        vid = f"{drive}_{cam[-2:]}" if dates[drive] == 1 else f"{date}_{drive}_{cam[-2:]}"  # one drive, two dates
        videos.append(Video(vid, seq, images, "driving", date, FPS, "png"))
        frames += [Frame(vid, n, p, by_cam[(seq, cam)].get(n, ("gap", ""))[0], K, K_hw, n / FPS)
                   for n, p in sorted(on_disk.items())]
    return videos, frames, twice


def import_kitti(src: Path, splits: Path, root: Path, dataset: str = "kitti", **options) -> dict:
    """Index KITTI raw for training: ``ROOT/<dataset>/index/{frames,videos}.parquet`` (see the module docstring).

    Args:
        src: KITTI raw sync, as unpacked.
        splits: the folder of the split files.
        root: the data root.
        dataset: the dataset's folder name under `root`.
        **options: :func:`curate.imports.common.index_images`'s ``jobs``, ``transcode``, ``jpeg_quality``, ``wait``.

    Returns:
        :func:`~curate.imports.common.index_images`'s summary, with ``twice`` (split lines naming a frame again).
    """
    videos, frames, twice = collect(Path(src), Path(splits))
    settings = {"kind": "kitti", "source": str(Path(src).resolve()), "splits": str(Path(splits).resolve())}
    return {**index_images(root, dataset, videos, frames, settings, **options), "twice": twice}
