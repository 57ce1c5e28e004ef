"""A slowly drifting camera in a textured box room, with exact depth: the slow-motion learning check.

SlowTV-like footage moves slowly: a few centimetres per frame at 10 FPS, a fraction of a degree of yaw. This
scene renders that case (issue 16): an axis-aligned box room about 6 m wide, 2.7 m high and 11 m deep (depths
mostly 1-10 m), seen by a pinhole camera (x right, y down, z forward; the world's y axis points down too) at
eye height. The camera drifts sideways and forwards (and back) around an ellipse of 1.5 x 3.2 m at 4-6 cm per
frame and yaws slowly (a 40-degree sinusoid: 0.4 degrees per frame RMS, 0.56 peak), with a little pitch.

Each pixel's ray is intersected with the box in numpy (the exit point of a ray from inside a box is the
nearest of the three candidate planes); the walls carry the tileable multi-scale noise of
``eval.synth.room.wall_textures``, tinted per wall and sampled bilinearly at a fixed density in texels per
metre (the noise holds no detail finer than 6 texels, so one sample per pixel does not alias). Depth is
the z-depth at the pixel centres (pixel centres at integer coordinates, as ``eval.synth.corridor``).

:func:`write_fixture` encodes the clip at 10 FPS as H.264 (grid frame k is source frame k) with a manifest
beside it, ready for ``kbr curate all --trim-s 0``; :func:`render_depth` gives the exact depth of any frame.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import av
import numpy as np

from kbr.eval.synth.room import TINTS, wall_textures

FPS = 10
TEXELS_PER_M = 96.0


@dataclass(frozen=True)
class SlowRoom:
    """The room, the camera and its path.

    Attributes:
        size: ``(width, height)`` in pixels.
        focal: fx = fy = focal * width (pixels).
        half: room half-extents (x, y, z) in metres; the room is centred on the origin.
        eye: camera height above the floor (m).
        axes: semi-axes (x, z) of the camera centre's ellipse (m).
        speed: mean speed along it (m per frame); it varies by ``speed_var`` with a period of 170 frames.
        speed_var: amplitude of the speed's variation (m per frame).
        yaw_deg: yaw amplitude (degrees) of a sinusoid of period ``yaw_period`` frames.
        yaw_period: frames per yaw cycle.
        seed: texture seed.
    """

    size: tuple[int, int] = (320, 192)
    focal: float = 0.75
    half: tuple[float, float, float] = (3.0, 1.35, 5.5)
    eye: float = 1.6
    axes: tuple[float, float] = (1.5, 3.2)
    speed: float = 0.05
    speed_var: float = 0.01
    yaw_deg: float = 40.0
    yaw_period: float = 450.0
    seed: int = 0

    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole intrinsics in pixels, principal point at the image centre."""
        w, h = self.size
        f = self.focal * w
        return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])

    def pose(self, i: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera-to-world rotation (3, 3) and centre (3,) at frame ``i``."""
        arc = self.speed * i - self.speed_var * 170 / (2 * np.pi) * (np.cos(2 * np.pi * i / 170) - 1)
        theta = _ellipse_angle(*self.axes, arc)
        c = np.array([self.axes[0] * np.sin(theta), self.half[1] - self.eye + 0.05 * np.sin(0.03 * i),
                      -self.axes[1] * np.cos(theta)])
        yaw = np.deg2rad(self.yaw_deg) * np.sin(2 * np.pi * i / self.yaw_period)
        pitch = np.deg2rad(3.0) * np.sin(2 * np.pi * i / 330 + 1.0)
        cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        return Ry @ Rx, c

    def motion(self, n_frames: int) -> dict:
        """Per-frame camera motion over ``n_frames``: translation (m) and yaw (degrees), min/mean/max."""
        poses = [self.pose(i) for i in range(n_frames)]
        step = np.linalg.norm(np.diff([c for _, c in poses], axis=0), axis=1)
        yaw = np.degrees(np.unwrap([np.arctan2(R[0, 2], R[2, 2]) for R, _ in poses]))
        dyaw = np.abs(np.diff(yaw))
        return {"step_m": (float(step.min()), float(step.mean()), float(step.max())),
                "yaw_deg": (float(dyaw.min()), float(np.sqrt(np.mean(dyaw**2))), float(dyaw.max()))}

    def textures(self) -> np.ndarray:
        """(6, S, S) float32 grey wall textures in [0, 1] (walls -x, +x, -y, +y, -z, +z)."""
        return wall_textures(self.seed, 512)


@lru_cache(maxsize=8)
def _ellipse_table(ax: float, az: float, n: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0, 2 * np.pi, n + 1)
    step = np.hypot(np.diff(ax * np.sin(theta)), np.diff(az * np.cos(theta)))
    return theta, np.concatenate([[0.0], np.cumsum(step)])


def _ellipse_angle(ax: float, az: float, arc: float) -> float:
    """The angle of the point ``arc`` metres along the ellipse ``(ax sin t, -az cos t)`` from ``t = 0``."""
    theta, length = _ellipse_table(float(ax), float(az))
    loops, rest = divmod(float(arc), float(length[-1]))
    return 2 * np.pi * loops + float(np.interp(rest, length, theta))


def _cast(room: SlowRoom, K: np.ndarray, hw: tuple[int, int], R: np.ndarray, c: np.ndarray,
          tex: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray]:
    """Ray-cast the room: (image (H, W, 3) float32 in [0, 255] or None, z-depth (H, W) float64)."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    d = rays @ R.T  # world directions; camera z = 1, so the ray parameter is the z-depth
    half = np.asarray(room.half)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = (np.sign(d) * half - c) / d
    t_axis[~np.isfinite(t_axis) | (t_axis <= 0)] = np.inf
    axis = np.argmin(t_axis, axis=1)
    n = np.arange(len(d))
    t = t_axis[n, axis]
    if tex is None:
        return None, t.reshape(h, w)
    hit = c + t[:, None] * d
    wall = 2 * axis + (d[n, axis] > 0)
    other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    tu = hit[n, other[:, 0]] * TEXELS_PER_M
    tv = hit[n, other[:, 1]] * TEXELS_PER_M
    s = tex.shape[1]
    u0, v0 = np.floor(tu), np.floor(tv)
    fu, fv = (tu - u0).astype(np.float32), (tv - v0).astype(np.float32)
    u0, v0 = u0.astype(np.int64) % s, v0.astype(np.int64) % s
    u1, v1 = (u0 + 1) % s, (v0 + 1) % s
    flat = tex.reshape(-1)
    base = wall * s * s
    grey = ((1 - fu) * (1 - fv) * flat[base + v0 * s + u0] + fu * (1 - fv) * flat[base + v0 * s + u1]
            + (1 - fu) * fv * flat[base + v1 * s + u0] + fu * fv * flat[base + v1 * s + u1])
    rgb = (0.15 + 0.8 * grey)[:, None] * TINTS[wall] * 255
    return rgb.reshape(h, w, 3), t.reshape(h, w)


def render_frame(room: SlowRoom, i: float, tex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i``: (image (H, W, 3) uint8, z-depth (H, W) float32 metres)."""
    w, h = room.size
    img, depth = _cast(room, room.K, (h, w), *room.pose(i), tex)
    return np.clip(img, 0, 255).astype(np.uint8), depth.astype(np.float32)


def render_depth(room: SlowRoom, frames: list[int]) -> np.ndarray:
    """(N, H, W) float32 z-depth of the given source frames."""
    w, h = room.size
    return np.stack([_cast(room, room.K, (h, w), *room.pose(i), None)[1] for i in frames]).astype(np.float32)


def render_clip(path: str | Path, n_frames: int = 600, room: SlowRoom | None = None, crf: int = 18) -> SlowRoom:
    """Encode ``n_frames`` at 10 FPS as H.264 (grid frame k is source frame k); returns the scene."""
    room = room or SlowRoom()
    tex = room.textures()
    w, h = room.size
    with av.open(str(path), "w", options={"movflags": "faststart"}) as out:
        stream = out.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": str(crf), "preset": "veryfast", "g": str(2 * FPS)}
        for i in range(n_frames):
            img, _ = render_frame(room, i, tex)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return room


def write_fixture(folder: str | Path, n_frames: int = 600, video_id: str = "slowroom01",
                  room: SlowRoom | None = None) -> tuple[Path, SlowRoom]:
    """Render the clip and a manifest ``slowroom.csv`` beside it; returns (manifest path, scene)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    room = render_clip(folder / f"{video_id}.mp4", n_frames, room)
    manifest = folder / "slowroom.csv"
    with open(manifest, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["video_id", "path", "category", "subcategory", "trim_start_s", "trim_end_s"])
        wr.writerow([video_id, f"{video_id}.mp4", "natural", "room", 0, 0])
    return manifest, room
