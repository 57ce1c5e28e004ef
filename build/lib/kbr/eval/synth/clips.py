"""Synthetic fixture videos with ground truth, shared by the tests, the demo and the benchmarks.

Every rendered frame shows a random texture seen through a camera that pans along a smooth path, plus
a machine-readable strip across the top that encodes the source frame number (16 black/white blocks,
most significant bit first, Gray-coded so that consecutive frames differ in one block only and the
strip never looks like a cut). `read_code` recovers the number from a decoded or JPEG-compressed
image, so a test can tell exactly which source frame an extracted image came from.

`render_tour` renders an edited real-estate-style tour: shots joined by hard cuts at known frames,
with camera motion chosen per shot (pan, static, zoom, blurred pan) for the CribsTV shot filters.

Run ``python -m kbr.eval.synth clips OUT`` to write the bundled demo clips (videos + a manifest with a ``path``
column), ``python -m kbr.eval.synth clip OUT`` to render one clip.
"""

from __future__ import annotations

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
        """Length in seconds: the last frame's time plus one frame (constant rate only)."""
        return self.pts_s[-1] + (float(1 / self.fps) if self.fps else 0.0)


def texture(width: int, height: int, seed: int = 0, detail: bool = False) -> np.ndarray:
    """A random RGB texture, (H, W, 3) uint8: smooth gradients, plus sharp edges when `detail`."""
    rng = np.random.default_rng(seed)
    layers = []
    for cells in (6, 24):
        small = rng.integers(0, 256, size=(max(2, cells * height // width), cells, 3))
        layers.append(np.asarray(Image.fromarray(small.astype(np.uint8)).resize((width, height), Image.BICUBIC)))
    img = 0.65 * layers[0].astype(np.float32) + 0.35 * layers[1].astype(np.float32)
    if detail:  # furniture-like rectangles with hard edges: what a sharp indoor frame has plenty of
        for _ in range(width * height // 900):
            x, y = rng.integers(0, width), rng.integers(0, height)
            w, h = rng.integers(3, 24, size=2)
            img[y : y + h, x : x + w] = rng.integers(0, 256, size=3)
    return np.clip(img, 0, 255).astype(np.uint8)


def draw_code(img: np.ndarray, value: int) -> None:
    """Draw `value` (Gray-coded) as CODE_BITS blocks along the top of `img` (H, W, 3) in place."""
    value ^= value >> 1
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
    shift = value >> 1
    while shift:  # Gray code back to binary
        value ^= shift
        shift >>= 1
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
        seed: texture seed.
        crf: x264 constant rate factor.
        preset: x264 preset.

    Returns:
        What was written.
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


@dataclass(frozen=True)
class Shot:
    """One shot of a tour: `kind` is pan, static, zoom or blur (a pan seen through a defocused lens)."""

    kind: str
    n_frames: int


def _shot_frame(tex: np.ndarray, shot: Shot, j: int, size: tuple[int, int]) -> np.ndarray:
    width, height = size
    if shot.kind == "zoom":  # scale about the image centre, 1.0 -> 1.6 over the shot
        s = 1.0 + 0.6 * j / max(1, shot.n_frames - 1)
        cw, ch = width / s, height / s
        x0, y0 = (tex.shape[1] - cw) / 2, (tex.shape[0] - ch) / 2
        img = Image.fromarray(tex).resize(size, Image.BILINEAR, box=(x0, y0, x0 + cw, y0 + ch))
        return np.asarray(img).copy()
    x, y = (0, 0) if shot.kind == "static" else (2 * j, j // 2)
    img = tex[y : y + height, x : x + width].copy()
    if shot.kind == "blur":
        from PIL import ImageFilter

        img = np.asarray(Image.fromarray(img).filter(ImageFilter.GaussianBlur(3))).copy()
    return img


def render_tour(path: str | Path, shots: list[Shot], *, fps: int = 30, size: tuple[int, int] = (320, 180),
                gop: int = 60, seed: int = 0, crf: int = 20) -> tuple[Rendered, list[int]]:
    """Render shots joined by hard cuts; returns the clip and the first source frame of every shot."""
    width, height = size
    starts, n = [], 0
    for shot in shots:
        starts.append(n)
        n += shot.n_frames
    textures = [texture(width + 2 * s.n_frames + 8, height + s.n_frames // 2 + 8, seed + 10 * i, detail=True)
                for i, s in enumerate(shots)]
    with av.open(str(path), "w", options={"movflags": "faststart"}) as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"crf": str(crf), "preset": "veryfast", "g": str(gop)}
        i = 0
        for shot, tex in zip(shots, textures):
            for j in range(shot.n_frames):
                img = _shot_frame(tex, shot, j, size)
                draw_code(img, i)
                for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                    out.mux(packet)
                i += 1
        for packet in stream.encode():
            out.mux(packet)
    return Rendered(Path(path), tuple(k / fps for k in range(n)), Fraction(fps), size), starts


def write_demo(out: Path) -> Path:
    """Write the bundled demo clips into ``out`` (clips already there are kept); returns ``demo.csv``'s path.

    Three short clips (25, 30, 29.97 FPS) with ``demo.csv``, and one edited tour with ``cribstv_demo.csv``
    (its shots: pan, static, pan, zoom, blur, a 0.7 s pan, pan, pan).
    """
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
    _write_csv(manifest, rows)
    tour = out / "demo_tour01.mp4"
    if not tour.exists():
        render_tour(tour, [Shot("pan", 120), Shot("static", 90), Shot("pan", 150), Shot("zoom", 90),
                           Shot("blur", 90), Shot("pan", 20), Shot("pan", 150), Shot("pan", 120)], seed=7)
    _write_csv(out / "cribstv_demo.csv", [{"video_id": "demo_tour01", "path": tour.name, "category": "indoor",
                                           "subcategory": "house"}])
    return manifest


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)



# -- real-world footage: other codecs and containers, rotation, broken timestamps, damaged files --------------

_PIX_FMTS = {"mjpeg": "yuvj420p", "cinepak": "rgb24"}  # what each encoder takes; others yuv420p


def render_clip(
    path: str | Path,
    *,
    codec: str = "libx264",
    fps: Fraction | int | float = 25,
    duration_s: float | None = None,
    pts_s: list[float] | None = None,
    time_base: Fraction | None = None,
    size: tuple[int, int] = (160, 96),
    rotation: int = 0,
    bframes: int | None = None,
    gop: int = 25,
    seed: int = 0,
    detail: bool = False,
    pix_fmt: str | None = None,
    options: dict[str, str] | None = None,
) -> Rendered:
    """Encode the code-strip pan of `render_video` with any PyAV encoder into any container (by suffix).

    Args:
        path: output file; its suffix picks the container (``.avi``, ``.mp4``, ``.mkv``, ...).
        codec: PyAV encoder name: ``libx264``, ``mpeg4``, ``msmpeg4v2``, ``mjpeg``, ``cinepak``, ...
        fps: constant frame rate (ignored when `pts_s` is given).
        duration_s: length for a constant-rate clip.
        pts_s: explicit presentation times for a variable-frame-rate clip (not for AVI).
        time_base: stream time base for `pts_s` (default 1/90000; phones often write 1/600).
        size: (width, height) as *displayed*; with a quarter-turn `rotation` the coded picture is
            (height, width).
        rotation: counter-clockwise degrees a player turns the coded picture by (the display matrix,
            PyAV's ``VideoFrame.rotation``): a phone held upright writes -90. The picture is drawn upright
            (code strip on top, as displayed) and stored turned the other way, as a phone sensor does.
        bframes: the encoder's ``max_b_frames`` (None: the encoder's default).
        gop: keyframe interval in frames.
        seed: texture seed.
        detail: add hard-edged rectangles to the texture (sharp enough for the CribsTV blur filter).
        pix_fmt: the encoder's pixel format (default: what the codec takes).
        options: encoder options (libx264 defaults to crf 20, preset veryfast).

    Returns:
        What was written; `size` is the displayed size.
    """
    path = Path(path)
    width, height = size
    if pts_s is None:
        rate = Fraction(30000, 1001) if fps in (29.97, "29.97") else Fraction(fps).limit_denominator(1001)
        n = int(round(duration_s * rate))
        time_base = 1 / rate
        pts = list(range(n))
    else:
        rate = None
        time_base = time_base or Fraction(1, 90000)
        pts = [int(round(t / time_base)) for t in pts_s]
    times = [p * time_base for p in pts]
    turns = round(rotation / 90) % 4
    coded = (height, width) if turns % 2 else (width, height)
    margin_x, margin_y = width // 2, height // 2
    tex = texture(width + margin_x, height + margin_y, seed, detail=detail)
    if options is None and codec == "libx264":
        options = {"crf": "20", "preset": "veryfast"}
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=rate or 30)
        stream.width, stream.height = coded
        stream.pix_fmt = pix_fmt or _PIX_FMTS.get(codec, "yuv420p")
        stream.time_base = time_base
        stream.codec_context.time_base = time_base
        stream.codec_context.gop_size = gop
        if bframes is not None:
            stream.codec_context.max_b_frames = bframes
        if options:
            stream.options = dict(options)
        if rotation:
            stream.set_display_rotation(rotation)
        for i, (p, t) in enumerate(zip(pts, times)):
            x, y = camera_offset(float(t), margin_x, margin_y)
            img = tex[y : y + height, x : x + width].copy()
            draw_code(img, i)
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(np.rot90(img, -turns)), format="rgb24")
            frame.pts, frame.time_base = p, time_base
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return Rendered(path, tuple(float(t) for t in times), rate, size)


def phone_times(duration_s: float, fps: float = 30.0, seed: int = 0, drops: int = 3) -> list[float]:
    """Presentation times of a phone-like variable frame rate: jittered intervals and a few dropped frames."""
    rng = np.random.default_rng(seed)
    steps = (1 / fps) * (1 + rng.uniform(-0.15, 0.15, size=int(duration_s * fps) + 1))
    for k in rng.choice(len(steps), size=drops, replace=False):
        steps[k] += 2 / fps  # a frame the phone dropped: its neighbour is shown three intervals long
    times = np.concatenate([[0.0], np.cumsum(steps)])
    return [float(t) for t in times if t < duration_s]


def render_phone_clip(path: str | Path, *, duration_s: float = 8.0, size: tuple[int, int] = (180, 320),
                      rotation: int = -90, seed: int = 0, detail: bool = False) -> Rendered:
    """A portrait phone clip: H.264 with B-frames, variable frame rate on a 1/600 s time base.

    Stored landscape with a display matrix that turns it upright (`render_clip`); `size` is the upright size.
    """
    return render_clip(path, pts_s=phone_times(duration_s, seed=seed), time_base=Fraction(1, 600), size=size,
                       rotation=rotation, gop=30, seed=seed, detail=detail)


def remux(src: str | Path, dst: str | Path, *, offset_s: float = 0.0, pts_from_dts: bool = False,
          drop_first: int = 0) -> Path:
    """Copy the video packets of `src` into `dst` (container by suffix), bending their timestamps.

    Args:
        src: a file with one video stream.
        dst: output file.
        offset_s: shift every timestamp so that the first packet's dts is this late (a start offset).
        pts_from_dts: write pts = dts, as some muxers do for B-frame video (presentation times then
            follow decode order, not display order).
        drop_first: leave out the first packets (a stream cut between keyframes: nothing decodes before
            the next keyframe).
    """
    with av.open(str(src)) as inp:
        ist = inp.streams.video[0]
        packets = [p for p in inp.demux(ist) if p.dts is not None][drop_first:]
        shift = int(round(offset_s / ist.time_base)) - packets[0].dts
        with av.open(str(dst), "w") as out:
            ost = out.add_stream_from_template(ist)
            for p in packets:
                if pts_from_dts:
                    p.pts = p.dts
                p.pts, p.dts = p.pts + shift, p.dts + shift
                p.stream = ost
                out.mux(p)
    return Path(dst)


def truncate(src: str | Path, dst: str | Path, fraction: float) -> Path:
    """The first `fraction` of the bytes of `src` (a header-first MP4 keeps its index: a cut download)."""
    data = Path(src).read_bytes()
    Path(dst).write_bytes(data[: int(len(data) * fraction)])
    return Path(dst)


def damage(src: str | Path, dst: str | Path, at: float = 0.5, n_bytes: int = 2000) -> Path:
    """`src` with `n_bytes` zeroed from `at` (a fraction of its size): a damaged disk or transfer."""
    data = bytearray(Path(src).read_bytes())
    start = int(len(data) * at)
    data[start : start + n_bytes] = bytes(len(data[start : start + n_bytes]))
    Path(dst).write_bytes(bytes(data))
    return Path(dst)
