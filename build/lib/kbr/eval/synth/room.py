"""A textured room seen by a known pinhole camera: ground truth for the COLMAP intrinsics stage.

The room is an axis-aligned box of six textured walls. A pinhole camera (640x360, f = 500 px, principal
point at the image centre unless told otherwise) moves inside it along a smooth path that translates sideways and
forwards while it yaws and pitches, so the walls at different depths give real parallax. Each pixel's ray
is intersected with the box in numpy (the exit point of a ray from inside a box is the nearest of the
three candidate planes), and the wall's texture is sampled bilinearly at a fixed density in texels per
metre. The texture is multi-scale noise, rich in blob-like structure that SIFT finds at several scales.

Frames are written the way the frame stage writes them, under
``<root>/<dataset>/frames/<video_id>/<segment:04d>/<frame:07d>.jpg`` plus the ``_frames.parquet`` part, with
frame numbers on a SlowTV-like grid (segment `s` holds frames ``s * 250 + j``).

Camera convention (COLMAP/OpenCV): x right, y down, z forward; the world's y axis points down too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from kbr.curate.index import FRAME_PART

HALF = np.array([3.0, 1.5, 3.0])  # room half-extents (m): 6 m wide, 3 m high, 6 m deep
TEXELS_PER_M = 128.0
TEX_SIZE = 1024  # texels; textures wrap every 8 m
TINTS = np.array([[1.0, 0.85, 0.7], [0.7, 0.9, 1.0], [0.9, 0.9, 0.9], [0.6, 0.55, 0.5],
                  [1.0, 0.95, 0.8], [0.75, 1.0, 0.75]], dtype=np.float32)  # per wall: -x, +x, -y, +y, -z, +z


@dataclass(frozen=True)
class RoomSequence:
    """What was rendered.

    Attributes:
        rows: one ``(segment, frame, relpath)`` per image, in time order; paths relative to `root`.
        size: ``(width, height)`` in pixels.
        K: (3, 3) intrinsics in pixels.
        centers: (N, 3) camera centres in metres (world frame).
    """

    root: Path
    dataset: str
    video_id: str
    rows: tuple[tuple[int, int, str], ...]
    size: tuple[int, int]
    K: np.ndarray
    centers: np.ndarray


def wall_textures(seed: int = 0, size: int = TEX_SIZE) -> np.ndarray:
    """Six grey textures of tileable multi-scale noise, (6, size, size) float32 in [0, 1].

    White noise is shaped in the Fourier domain (amplitude ~ 1/frequency, cut above 1/3 of the band), so
    the texture wraps without seams and holds structure from metres down to a few texels.
    """
    rng = np.random.default_rng(seed)
    fy, fx = np.meshgrid(np.fft.fftfreq(size), np.fft.fftfreq(size), indexing="ij")
    freq = np.hypot(fx, fy)
    amp = np.where((freq > 0) & (freq < 1 / 6), 1.0 / np.maximum(freq, 1e-6), 0.0)
    out = np.empty((6, size, size), np.float32)
    for w in range(6):
        noise = np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * amp).real
        lo, hi = np.percentile(noise, (1, 99))
        out[w] = np.clip((noise - lo) / (hi - lo), 0, 1)
    return out


def camera_path(s: np.ndarray | float, static: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Pose at normalised time `s` in [0, 1].

    Returns:
        (center (3,) metres, R (3, 3) world-from-camera rotation). A static camera sits at ``s = 0.5``.
    """
    s = 0.5 if static else float(s)
    center = np.array([1.2 * (s - 0.5) * 2 - 0.5, 0.15 * np.sin(2 * np.pi * s), -1.2 + 0.6 * np.sin(np.pi * s)])
    yaw = np.deg2rad(25.0 + 20.0 * np.sin(1.5 * np.pi * s))  # looks into the far right corner
    pitch = np.deg2rad(6.0 * np.sin(2 * np.pi * s))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return center, r_yaw @ r_pitch


def render_view(tex: np.ndarray, K: np.ndarray, size: tuple[int, int], center: np.ndarray,
                R: np.ndarray) -> np.ndarray:
    """Ray-trace one view of the room, (H, W, 3) uint8.

    Args:
        tex: (6, S, S) wall textures in [0, 1].
        K: (3, 3) pinhole intrinsics in pixels.
        size: ``(width, height)``.
        center: (3,) camera centre inside the room (m).
        R: (3, 3) world-from-camera rotation.
    """
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    d = rays @ R.T
    with np.errstate(divide="ignore"):
        t_axis = (np.sign(d) * HALF - center) / d  # distance to the wall each axis points at
    t_axis[~np.isfinite(t_axis)] = np.inf
    axis = np.argmin(t_axis, axis=1)
    t = t_axis[np.arange(len(d)), axis]
    hit = center + t[:, None] * d
    wall = 2 * axis + (d[np.arange(len(d)), axis] > 0)
    # texture coordinates: the two axes in the wall's plane, at a fixed density, wrapped
    other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    tu = hit[np.arange(len(d)), other[:, 0]] * TEXELS_PER_M
    tv = hit[np.arange(len(d)), other[:, 1]] * TEXELS_PER_M
    s = tex.shape[1]
    u0, v0 = np.floor(tu), np.floor(tv)
    fu, fv = (tu - u0).astype(np.float32), (tv - v0).astype(np.float32)
    u0, v0 = u0.astype(np.int64) % s, v0.astype(np.int64) % s
    u1, v1 = (u0 + 1) % s, (v0 + 1) % s
    flat = tex.reshape(-1)
    base = wall * s * s

    def at(vv, uu):
        return flat[base + vv * s + uu]

    grey = ((1 - fu) * (1 - fv) * at(v0, u0) + fu * (1 - fv) * at(v0, u1)
            + (1 - fu) * fv * at(v1, u0) + fu * fv * at(v1, u1))
    rgb = (0.15 + 0.8 * grey)[:, None] * TINTS[wall]
    return np.clip(rgb * 255, 0, 255).astype(np.uint8).reshape(h, w, 3)


def render_room(root: Path, n_frames: int = 80, *, dataset: str = "room", video_id: str = "room",
                size: tuple[int, int] = (640, 360), f: float = 500.0,
                principal_point: tuple[float, float] | None = None, segment_len: int = 100,
                static: bool = False, seed: int = 0, quality: int = 92) -> RoomSequence:
    """Render a sequence and write it in the frame stage's layout (JPEGs + ``_frames.parquet``).

    Args:
        root: data root; frames go to ``root/dataset/frames/video_id/``.
        n_frames: number of images; the path always spans the same motion, whatever the count.
        size: ``(width, height)`` in pixels.
        f: focal length in pixels (square pixels).
        principal_point: ``(cx, cy)`` in pixels, image centre by default.
        segment_len: frames per segment (SlowTV keeps 100 of every 250).
        dataset: dataset folder name under ``root``.
        video_id: video folder name (and the parquet part's ``video_id``).
        static: keep the camera still (no parallax); a little sensor noise keeps JPEGs distinct.
        seed: texture (and noise) seed.
        quality: JPEG quality.

    Returns:
        What was rendered.
    """
    w, h = size
    cx, cy = principal_point or (w / 2, h / 2)
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    tex = wall_textures(seed)
    rng = np.random.default_rng(seed + 1)
    out_dir = Path(root) / dataset / "frames" / video_id
    rows, part, centers = [], [], []
    for i in range(n_frames):
        segment, j = divmod(i, segment_len)
        frame = segment * 250 + j
        center, R = camera_path(i / max(1, n_frames - 1), static=static)
        img = render_view(tex, K, size, center, R)
        if static:
            img = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        path = out_dir / f"{segment:04d}" / f"{frame:07d}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(path, quality=quality)
        rel = path.relative_to(root).as_posix()
        rows.append((segment, frame, rel))
        part.append({"video_id": video_id, "segment": segment, "frame": frame, "time_s": frame / 10,
                     "path": rel, "width": w, "height": h})
        centers.append(center)
    pq.write_table(pa.Table.from_pylist(part, schema=FRAME_PART), out_dir / "_frames.parquet")
    return RoomSequence(Path(root), dataset, video_id, tuple(rows), size, K, np.array(centers))
