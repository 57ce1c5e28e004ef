"""Contact sheets for manual shot review: one HTML page and one PNG grid per video under ``report/contact/``.

Each tile shows a shot's first, middle and last sampled frame (``thumbnails``) with its number, duration
and verdict: a shot whose first and last frames show different rooms hides a missed cut. Under the tiles
is the detector's score strip (``<video_id>/scores.png``, drawn by `write_strip` when the shots are
detected): the per-frame score PySceneDetect compared with the threshold (red line), the cuts it made
(blue) and, in orange, the score peak of each long shot, where a cut may be missed. Long shots (the rule
is in `curate.shots.detect`) say so on their tile, and their hints, with a threshold to try, are listed at
the top of the page and under the strip of the PNG. A reviewer who disagrees with a ``keep`` adds
``video_id,scene,reason`` to the rejects file, which every rebuild applies.
"""

from __future__ import annotations

import html
import io
import textwrap
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from kbr.curate.util import atomic_write_bytes

FRAME_W, CAPTION_H, LINE_H, COLUMNS = 128, 18, 12, 3
TILE_W = 3 * FRAME_W  # first, middle and last frame side by side
SHEET_W = COLUMNS * (TILE_W + 6)
STRIP_H = 130
HINT_CHARS = TILE_W // 6  # the default PIL font is about 6 px a character


def caption(shot: dict) -> str:
    """A shot's label: scene number, length in seconds and keep or reject verdict."""
    verdict = "keep" if shot["keep"] else f"reject: {shot['reject_reason']}"
    return f"#{shot['scene']}  {shot['end_s'] - shot['start_s']:.1f} s  {verdict}"


def thumbnails(shot: dict) -> list[str | None]:
    """The shot's first, middle and last frame file names (records without ``thumbnails``: the first only)."""
    return list(shot.get("thumbnails") or [shot.get("thumbnail")])


def hints(shots: list[dict]) -> list[str]:
    """The sheet's hint lines, ``#<scene>: <hint>``, for the long shots."""
    return [f"#{s['scene']}: {s['hint']}" for s in shots if s.get("hint")]


def write_html(video_id: str, shots: list[dict], folder: Path) -> Path:
    """``folder/<video_id>.html`` with thumbnails and the score strip from ``folder/<video_id>/``."""
    vid = html.escape(video_id)
    tiles = []
    for s in shots:
        colour = "#2a2" if s["keep"] else "#c22"
        imgs = "".join(f'<img src="{vid}/{html.escape(t)}" width="{FRAME_W}">' for t in thumbnails(s) if t) \
            or "<div>(no thumbnail)</div>"
        hint = f'<br><b style="color:#c60">{html.escape(s["hint"])}</b>' if s.get("hint") else ""
        tiles.append(f'<figure style="border:3px solid {colour};margin:4px;display:inline-block;'
                     f'width:{TILE_W}px;vertical-align:top">{imgs}'
                     f"<figcaption>{html.escape(caption(s))} · {s['start_s']:.2f}-{s['end_s']:.2f} s{hint}"
                     f"</figcaption></figure>")
    lines = hints(shots)
    items = "".join(f"<li>{html.escape(h)}</li>" for h in lines)
    notes = ("<p><b>Possible missed cuts</b> (long shots): look at their first and last frames; to split them, "
             "rerun <code>kbr curate</code> with the suggested option (and <code>--force</code> where their frames "
             f"are extracted).</p><ul>{items}</ul>") if lines else ""
    strip = (f'<h2>Detector score</h2><img src="{vid}/scores.png" width="{SHEET_W}">'
             if (folder / video_id / "scores.png").is_file() else "")
    page = (f"<!doctype html><meta charset='utf-8'><title>{vid} shots</title>"
            f"<h1>{vid}: {sum(s['keep'] for s in shots)} of {len(shots)} shots kept</h1>"
            "<p>To reject a kept shot, add <code>video_id,scene,reason</code> to the rejects file. Each tile shows "
            "the first, middle and last sampled frame of its shot.</p>" + notes
            + "".join(tiles) + strip)
    out = folder / f"{video_id}.html"
    atomic_write_bytes(out, page.encode())
    return out


def _frame(path: Path | None, height: int | None = None) -> Image.Image:
    img = Image.open(path).convert("RGB") if path and path.is_file() else Image.new("RGB", (FRAME_W, 72))
    return img.resize((FRAME_W, height or max(1, round(img.height * FRAME_W / img.width))))


def write_png(video_id: str, shots: list[dict], folder: Path) -> Path:
    """``folder/<video_id>.png``: the same tiles as a grid image, then the score strip and the hints."""
    frames = []
    for s in shots:
        names = thumbnails(s)
        first = _frame(folder / video_id / names[0] if names[0] else None)
        frames.append([first] + [_frame(folder / video_id / n if n else None, first.height) for n in names[1:]])
    notes = {s["scene"]: textwrap.wrap(s["hint"], HINT_CHARS) for s in shots if s.get("hint")}
    frame_h = max((f[0].height for f in frames), default=72)
    tile_h = frame_h + CAPTION_H + LINE_H * max((len(v) for v in notes.values()), default=0)
    rows = max(1, -(-len(shots) // COLUMNS))
    strip_path = folder / video_id / "scores.png"
    strip = Image.open(strip_path).convert("RGB") if strip_path.is_file() else None
    lines = [w for h in hints(shots) for w in textwrap.wrap(h, SHEET_W // 6 - 2)]
    grid_h = rows * (tile_h + 6)
    height = grid_h + (strip.height + 6 if strip else 0) + (LINE_H * len(lines) + 6 if lines else 0)
    sheet = Image.new("RGB", (SHEET_W, height), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (s, imgs) in enumerate(zip(shots, frames)):
        x, y = (i % COLUMNS) * (TILE_W + 6) + 3, (i // COLUMNS) * (tile_h + 6) + 3
        draw.rectangle([x - 3, y - 3, x + TILE_W + 2, y + tile_h + 2], fill="#2a2" if s["keep"] else "#c22")
        draw.rectangle([x, y, x + TILE_W - 1, y + tile_h - 1], fill="white")
        for j, img in enumerate(imgs):
            sheet.paste(img, (x + j * FRAME_W, y))
        draw.text((x + 3, y + frame_h + 3), caption(s), fill="black")
        for k, line in enumerate(notes.get(s["scene"], [])):
            draw.text((x + 3, y + frame_h + CAPTION_H + k * LINE_H), line, fill="#c60")
    y = grid_h
    if strip:
        sheet.paste(strip.resize((SHEET_W, strip.height)) if strip.width != SHEET_W else strip, (0, y + 3))
        y += strip.height + 6
    for k, line in enumerate(lines):
        draw.text((6, y + k * LINE_H), line, fill="#c60")
    out = folder / f"{video_id}.png"
    tmp = folder / f".tmp-{video_id}.png"
    sheet.save(tmp)
    tmp.replace(out)
    return out


def _tick_step(duration_s: float, most: int = 12) -> float:
    return next((s for s in (1, 2, 5, 10, 15, 30, 60, 120, 300, 600) if duration_s / s <= most), 1200)


def write_strip(path: Path, scores: dict, shots: list[dict], duration_s: float, width: int = SHEET_W) -> Path:
    """Draw the detector's per-frame score over time as a PNG at `path`.

    Args:
        path: the PNG to write (by temporary name and rename).
        scores: ``metric``, ``threshold``, ``fps`` and ``values`` (one per frame, None where there is none),
            as `curate.shots.detect.detect_video` stores them.
        shots: the shot records: a cut (blue) at every start but the first, and the ``peak_s`` of each shot
            with a ``hint`` (orange).
        duration_s: the video's length, the strip's time axis.
        width: the strip's width in pixels.
    """
    values = np.array([np.nan if v is None else v for v in scores["values"]], dtype=np.float64)
    threshold, fps = float(scores["threshold"]), float(scores["fps"])
    duration_s = max(duration_s, len(values) / fps, 1e-6)
    left, right, top, bottom = 34, 8, 16, 16
    pw, ph = width - left - right, STRIP_H - top - bottom
    img = Image.new("RGB", (width, STRIP_H), "white")
    draw = ImageDraw.Draw(img)
    ymax = 2 * threshold if threshold > 0 else max(1.0, float(np.nanmax(values, initial=1.0)))

    def x_at(t: float) -> int:
        return left + min(pw - 1, max(0, round(t / duration_s * (pw - 1))))

    def y_at(v: float) -> int:
        return top + ph - 1 - round(min(max(v, 0.0), ymax) / ymax * (ph - 1))

    draw.rectangle([left, top, left + pw - 1, top + ph - 1], fill="#f4f4f4")
    if len(values):  # the highest score of the frames that fall in each pixel column, so no peak is lost
        cols = np.full(pw, -np.inf)
        xs = np.array([x_at(i / fps) - left for i in range(len(values))])
        np.maximum.at(cols, xs, np.nan_to_num(values, nan=-np.inf))
        for c in np.flatnonzero(np.isfinite(cols)):
            draw.line([(left + c, top + ph - 1), (left + c, y_at(cols[c]))], fill="#555")
    for s in shots[1:]:
        x = x_at(s["start_s"])
        draw.line([(x, top), (x, top + ph - 1)], fill="#27c", width=1)
    for s in shots:
        if s.get("hint") and s.get("peak_s") is not None:
            x, y = x_at(s["peak_s"]), y_at(s["peak_score"])  # above the peak's own bar, which stays visible
            draw.line([(x, top), (x, max(top, y - 3))], fill="#f80", width=2)
            draw.polygon([(x - 4, y - 8), (x + 4, y - 8), (x, y - 2)], fill="#f80")
            draw.text((min(x + 5, width - 60), top + 2), f"{s['peak_s']:.1f} s?", fill="#c60")
    yt = y_at(threshold)
    draw.line([(left, yt), (left + pw - 1, yt)], fill="#d22", width=1)
    draw.text((2, yt - 5), f"{threshold:g}", fill="#d22")
    draw.text((2, top - 2), f"{ymax:g}", fill="#555")
    step = _tick_step(duration_s)
    for k in range(int(duration_s // step) + 1):
        x = x_at(k * step)
        draw.line([(x, top + ph), (x, top + ph + 3)], fill="black")
        draw.text((x - 6, top + ph + 4), f"{k * step:g}s", fill="black")
    draw.text((left, 2), f"{scores['metric']} per frame (clipped at {ymax:g}); threshold {threshold:g} (red); "
                         "cuts (blue); possible missed cuts (orange)", fill="black")
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
    return path
