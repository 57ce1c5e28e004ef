"""Synthetic fixture videos with ground truth, shared by the tests, the demo and the benchmarks.

Every rendered frame shows a smooth low-frequency texture seen through a camera that pans along a
smooth path, plus a machine-readable strip across the top that encodes the source frame number
(16 black/white blocks, most significant bit first). `read_code` recovers the number from a decoded
or JPEG-compressed image, so a test can tell exactly which source frame an extracted image came from.

Run ``python -m tests.synth demo OUT`` to write the bundled demo (videos + a manifest with a ``path``
column).
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from PIL import Image

CODE_BITS = 16


@dataclass(frozen=True)
class Rendered:
    """What was written: the file and each source frame's presentation time in seconds."""

    path: Path
    pts_s: tuple[float, ...]
    fps: Fraction | None
    size: tuple[int, int]  # (width, height)

    @property
    def duration_s(self) -> float:
        return self.pts_s[-1] + (float(1 / self.fps) if self.fps else 0.0)


def texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A smooth random RGB texture, (H, W, 3) uint8, cheap for H.264 yet full of gradients."""
    rng = np.random.default_rng(seed)
    layers = []
    for cells in (6, 24):
        small = rng.integers(0, 256, size=(max(2, cells * height // width), cells, 3))
        layers.append(np.asarray(Image.fromarray(small.astype(np.uint8)).resize((width, height), Image.BICUBIC)))
    img = 0.65 * layers[0].astype(np.float32) + 0.35 * layers[1].astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def draw_code(img: np.ndarray, value: int) -> None:
    """Draw `value` as CODE_BITS blocks along the top of `img` (H, W, 3) in place."""
    h, w = img.shape[:2]
    strip, block = max(8, h // 8), w // CODE_BITS
    for bit in range(CODE_BITS):
        on = (value >> (CODE_BITS - 1 - bit)) & 1
        img[:strip, bit * block : (bit + 1) * block] = 255 if on else 0


def read_code(img: np.ndarray) -> int:
    """Inverse of `draw_code` on a possibly lossy copy: sample each block's centre."""
    h, w = img.shape[:2]
    strip, block = max(8, h // 8), w // CODE_BITS
    value = 0
    for bit in range(CODE_BITS):
        y0, y1 = strip // 4, 3 * strip // 4
        x0, x1 = bit * block + block // 4, (bit + 1) * block - block // 4
        value = (value << 1) | int(img[y0:y1, x0:x1].mean() > 127)
    return value


def camera_offset(t: float, span_x: int, span_y: int) -> tuple[int, int]:
    """Smooth pan path (pixels) inside the texture margin; t in seconds."""
    x = 0.5 * span_x * (1 + np.sin(0.35 * t))
    y = 0.5 * span_y * (1 + np.sin(0.23 * t + 1.0))
    return int(round(x)), int(round(y))


def render_video(
    path: str | Path,
    *,
    fps: Fraction | int | float | None = 25,
    duration_s: float | None = None,
    pts_s: list[float] | None = None,
    size: tuple[int, int] = (160, 96),
    gop: int = 25,
    seed: int = 0,
    crf: int = 20,
    preset: str = "veryfast",
) -> Rendered:
    """Render and encode an H.264 MP4.

    Args:
        path: output file.
        fps: constant frame rate (ignored when `pts_s` is given). A float like 29.97 becomes 30000/1001.
        duration_s: length for a constant-rate video.
        pts_s: explicit presentation times for a variable-frame-rate video.
        size: (width, height), even numbers.
        gop: keyframe interval in frames.
    """
    path = Path(path)
    width, height = size
    if pts_s is None:
        rate = Fraction(30000, 1001) if fps in (29.97, "29.97") else Fraction(fps).limit_denominator(1001)
        n = int(round(duration_s * rate))
        times = [i / rate for i in range(n)]
        time_base = 1 / rate
        pts = list(range(n))
    else:
        rate = None
        time_base = Fraction(1, 90000)
        pts = [int(round(t * 90000)) for t in pts_s]
        times = [p * time_base for p in pts]
    margin_x, margin_y = width // 2, height // 2
    tex = texture(width + margin_x, height + margin_y, seed)
    with av.open(str(path), "w", options={"movflags": "faststart"}) as out:
        stream = out.add_stream("libx264", rate=rate or 30)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.time_base = time_base
        stream.codec_context.time_base = time_base
        stream.options = {"crf": str(crf), "preset": preset, "g": str(gop), "keyint_min": str(gop)}
        for i, (p, t) in enumerate(zip(pts, times)):
            x, y = camera_offset(float(t), margin_x, margin_y)
            img = tex[y : y + height, x : x + width].copy()
            draw_code(img, i)
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts, frame.time_base = p, time_base
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return Rendered(path, tuple(float(t) for t in times), rate, size)


def write_demo(out: Path) -> Path:
    """The bundled demo: three short clips (25, 30 and 29.97 FPS) and a manifest that points at them."""
    out.mkdir(parents=True, exist_ok=True)
    clips = [
        ("demo_hike01", 25, "natural", "forest"),
        ("demo_drive01", 30, "driving", ""),
        ("demo_scuba01", 29.97, "underwater", ""),
    ]
    rows = []
    for video_id, fps, category, sub in clips:
        file = out / f"{video_id}.mp4"
        if not file.exists():
            render_video(file, fps=fps, duration_s=75, size=(320, 192), gop=50, seed=len(rows))
        rows.append({"video_id": video_id, "path": file.name, "category": category, "subcategory": sub,
                     "trim_start_s": 5, "trim_end_s": 5})
    manifest = out / "demo.csv"
    with open(manifest, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    demo = sub.add_parser("demo", help="write the demo videos and manifest")
    demo.add_argument("out", type=Path)
    clip = sub.add_parser("clip", help="render one clip")
    clip.add_argument("out", type=Path)
    clip.add_argument("--fps", type=float, default=30)
    clip.add_argument("--duration", type=float, default=60)
    clip.add_argument("--size", default="1280x720")
    args = parser.parse_args()
    if args.cmd == "demo":
        print(write_demo(args.out))
    else:
        w, h = (int(v) for v in args.size.split("x"))
        print(render_video(args.out, fps=args.fps, duration_s=args.duration, size=(w, h), gop=60).path)


if __name__ == "__main__":
    main()
