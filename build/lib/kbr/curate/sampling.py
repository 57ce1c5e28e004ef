"""Pure rules for which frames are kept and how they are split. No I/O, exact rational arithmetic.

The 10-FPS grid is that of the whole video: grid frame ``k`` sits at ``t = k / fps`` seconds after the
start of the video stream. Frames inside the trimmed window ``trim_start <= t < duration - trim_end``
are numbered ``i = k - k0`` from the first one, ``k0 = ceil(trim_start * fps)``; with a trim that is a
multiple of ``1 / fps`` (the default 300 s) this is exactly ``t = trim_start + i / fps``. Frame ``i`` is
kept when ``i mod every < keep``; each kept run of `keep` frames is one segment, ``segment = i // every``.

CribsTV instead keeps every grid frame strictly inside a kept shot, ``start + margin <= t < end - margin``
(the margin keeps a frame detected one source frame off from straddling the cut), and each shot is one
segment, numbered by its shot number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction


def exact(x: float | int | str | Fraction) -> Fraction:
    """A Fraction from a decimal as written (0.1 -> 1/10, not the nearest binary float)."""
    return x if isinstance(x, Fraction) else Fraction(str(x))


@dataclass(frozen=True)
class Tick:
    """One kept grid frame: its whole-video grid index, time, index after the trim, and segment."""

    frame: int
    t: Fraction
    i: int
    segment: int


def grid_window(duration: Fraction, trim_start: Fraction, trim_end: Fraction, fps: Fraction) -> range:
    """Grid indices k with trim_start <= k/fps < duration - trim_end (empty when the video is too short)."""
    k0 = math.ceil(trim_start * fps)
    k1 = math.ceil((duration - trim_end) * fps)
    return range(k0, max(k0, k1))


def kept_blocks(window: range, fps: Fraction, keep: int, every: int) -> list[list[Tick]]:
    """The kept ticks of `window`, grouped into segments (``i mod every < keep``), in time order."""
    if not 0 < keep <= every:
        raise ValueError(f"need 0 < keep <= every, got keep={keep}, every={every}")
    blocks: list[list[Tick]] = []
    k0 = window.start
    for start in range(0, len(window), every):
        ticks = [Tick(k0 + i, (k0 + i) / fps, i, i // every) for i in range(start, min(start + keep, len(window)))]
        if ticks:
            blocks.append(ticks)
    return blocks


def shot_ticks(start_s: float, end_s: float, margin_s: float, fps: Fraction = Fraction(10)) -> range:
    """Grid frames k (t = k / fps) strictly inside a shot: start + margin <= t < end - margin."""
    k0 = math.ceil((exact(start_s) + exact(margin_s)) * fps)
    k1 = math.ceil((exact(end_s) - exact(margin_s)) * fps)
    return range(k0, max(k0, k1))


def shot_blocks(shots: list[tuple[int, float, float]], fps: Fraction, margin_s: float) -> list[list[Tick]]:
    """The ticks of each kept shot ``(scene, start_s, end_s)`` as one block; segment = scene number."""
    blocks = []
    for scene, start, end in shots:
        ks = shot_ticks(start, end, margin_s, fps)
        if len(ks):
            blocks.append([Tick(k, k / fps, k - ks.start, scene) for k in ks])
    return blocks


def assign_shot_splits(n_shots: int, train_frac: float = 0.95) -> list[str]:
    """Split labels for a video's kept shots in time order: the first `train_frac` of them train, the rest val.

    At least one shot goes to train whenever there is one (CribsTV's rule, applied per video).
    """
    n_train = min(n_shots, max(1, int(exact(train_frac) * n_shots))) if n_shots else 0
    return ["train"] * n_train + ["val"] * (n_shots - n_train)


def assign_splits(n: int, val_frac: float = 0.9, gap: int = 100) -> list[str]:
    """Split labels for a video's n kept frames in time order (the KBR rule).

    With m = int(val_frac * n): the first m - gap frames are ``train``, frames from m + gap on are ``val``
    and the 2 * gap frames between are ``gap`` (usable as support frames, never as targets), so no val
    target is within `gap` frames of a train target. Short videos end up with fewer (or no) val frames.
    """
    m = int(exact(val_frac) * n)
    n_train = max(0, m - gap)
    v0 = min(n, m + gap)
    return ["train"] * n_train + ["gap"] * (v0 - n_train) + ["val"] * (n - v0)
