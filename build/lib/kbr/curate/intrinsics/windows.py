"""Choosing the frames COLMAP sees: windows of consecutive kept frames, ranked by a cheap motion score.

Pure functions over a video's kept-frame rows; `curate.intrinsics.estimate` runs COLMAP on what they pick.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

Row = tuple[int, int, str]  # (segment, frame, path relative to the data root)


def candidate_windows(rows: list[Row], n_frames: int) -> list[tuple[int, int]]:
    """Windows of up to `n_frames` consecutive rows that never jump over a missing segment.

    Args:
        rows: one video's kept frames sorted by (segment, frame).
        n_frames: window length.

    Returns:
        ``(start, stop)`` row slices, sorted and unique; windows start at each segment's first frame and
        every ``n_frames // 2`` rows, and are full length wherever the run of adjacent segments allows.
    """
    runs, start = [], 0
    for i in range(1, len(rows) + 1):
        if i == len(rows) or rows[i][0] - rows[i - 1][0] > 1:
            runs.append((start, i))
            start = i
    stride = max(1, n_frames // 2)
    out: set[tuple[int, int]] = set()
    for lo, hi in runs:
        if hi - lo <= n_frames:
            out.add((lo, hi))
            continue
        starts = set(range(lo, hi, stride))
        starts |= {i for i in range(lo, hi) if i == lo or rows[i][0] != rows[i - 1][0]}
        for s in starts:
            s = min(s, hi - n_frames)
            out.add((s, s + n_frames))
    return sorted(out)


def spread(items: list, k: int) -> list:
    """At most `k` items evenly spaced over `items`, first and last included."""
    if len(items) <= k:
        return list(items)
    return [items[int(round(i))] for i in np.linspace(0, len(items) - 1, k)]


def thumbnail(path: Path, size: tuple[int, int] = (64, 36)) -> np.ndarray:
    """Grey thumbnail in [0, 1], (h, w) float32; JPEG draft mode decodes at 1/2..1/8 scale, so it is cheap."""
    from PIL import Image  # Pillow is in the curate extra, not the core install

    with Image.open(path) as img:
        img.draft("L", (size[0] * 2, size[1] * 2))
        return np.asarray(img.convert("L").resize(size, Image.BILINEAR), np.float32) / 255.0


def motion_score(thumbs: list[np.ndarray]) -> float:
    """Median over consecutive thumbnails of the mean absolute difference after removing each one's mean.

    Args:
        thumbs: grey thumbnails (h, w) in [0, 1], in time order.

    Returns:
        ~0 for a still camera (JPEG noise), a few hundredths and up for a moving one.
    """
    if len(thumbs) < 2:
        return 0.0
    diffs = [float(np.abs((a - a.mean()) - (b - b.mean())).mean()) for a, b in zip(thumbs, thumbs[1:])]
    return float(np.median(diffs))


def select_windows(scored: list[tuple[tuple[int, int], float]], params) -> list[tuple[int, int]]:
    """Rank candidate windows and keep the best `params.n_windows` that overlap each other by at most half.

    Args:
        scored: ``((start, stop), motion_score)`` per candidate.
        params: the stage's `IntrinsicsParams` (``n_windows``, ``min_frames``, ``min_motion``).

    Returns:
        Windows, best first: longest first, then most motion, then earliest. Windows shorter than
        `min_frames` or below `min_motion` are dropped.
    """
    ok = [(w, s) for w, s in scored if w[1] - w[0] >= params.min_frames and s >= params.min_motion]
    ok.sort(key=lambda ws: (-(ws[0][1] - ws[0][0]), -ws[1], ws[0][0]))
    picked: list[tuple[int, int]] = []
    for (lo, hi), _ in ok:
        if all(min(hi, b) - max(lo, a) <= (hi - lo) / 2 for a, b in picked):
            picked.append((lo, hi))
        if len(picked) == params.n_windows:
            break
    return picked
