"""A rendered corridor with exact depth: the learning check's fixture (and the training demo).

A pinhole camera (x right, y down, z forward) walks down a textured corridor: floor, ceiling, two side walls
and a far end wall, so depth ranges from about 1 m at the image edges to tens of metres at the centre. The
camera moves forward and sways sideways with a little yaw, which gives parallax everywhere. Each pixel's ray is
intersected with the five planes in numpy; textures (``eval.synth.clips.texture``) are sampled at a fixed
density in texels per metre, with 2x2 supersampling against aliasing. Depth is the z-depth at the pixel centres.

``python -m kbr.eval.synth corridor OUT`` writes ``OUT/corridor01.mp4`` and the manifest ``OUT/corridor.csv``
(``video_id,path,category,subcategory,trim_start_s,trim_end_s``) ready for ``kbr curate all``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from kbr.eval.synth.clips import texture

FLOOR_Y, CEIL_Y, WALL_X, END_Z = 1.0, -1.4, 1.6, 40.0
TEXELS_PER_M, TEX = 48.0, 512
FPS = 10


@dataclass(frozen=True)
class Corridor:
    """The corridor's camera and textures: image size, focal length (x width), walking speed, texture seed."""

    size: tuple[int, int] = (192, 128)  # (width, height)
    focal: float = 0.6  # fx = fy = focal * width
    speed: float = 0.05  # metres per frame
    seed: int = 0

    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole intrinsics in pixels, principal point at the image centre."""
        w, h = self.size
        return np.array([[self.focal * w, 0, (w - 1) / 2], [0, self.focal * w, (h - 1) / 2], [0, 0, 1]])

    def pose(self, i: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera-to-world rotation (3, 3) and centre (3,) at frame ``i``."""
        c = np.array([0.45 * np.sin(0.11 * i), 0.1 * np.sin(0.07 * i + 1), self.speed * i])
        yaw, pitch = 0.06 * np.sin(0.05 * i + 0.5), 0.03 * np.sin(0.08 * i)
        cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        return Ry @ Rx, c

    def textures(self) -> np.ndarray:
        """(5, TEX, TEX, 3) float32 textures of floor, ceiling, side walls and end wall."""
        return np.stack([texture(TEX, TEX, self.seed + 17 * k, detail=True) for k in range(5)]).astype(np.float32)


def _cast(K: np.ndarray, hw: tuple[int, int], R: np.ndarray, c: np.ndarray, tex: np.ndarray | None):
    """Ray-cast the corridor: (image (H, W, 3) float32 or None, z-depth (H, W))."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = rays_cam @ R.T  # world directions, camera z = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        cand = np.stack([
            np.where(d[..., 1] > 0, (FLOOR_Y - c[1]) / d[..., 1], np.inf),
            np.where(d[..., 1] < 0, (CEIL_Y - c[1]) / d[..., 1], np.inf),
            np.where(d[..., 0] > 0, (WALL_X - c[0]) / d[..., 0], np.inf),
            np.where(d[..., 0] < 0, (-WALL_X - c[0]) / d[..., 0], np.inf),
            np.where(d[..., 2] > 0, (END_Z - c[2]) / d[..., 2], np.inf),
        ])
    plane = cand.argmin(0)
    t = cand.min(0)  # ray parameter = camera z-depth, since rays have camera z = 1
    if tex is None:
        return None, t
    p = c + t[..., None] * d
    a = np.choose(plane, [p[..., 0], p[..., 0], p[..., 2], p[..., 2], p[..., 0]])
    b = np.choose(plane, [p[..., 2], p[..., 2], p[..., 1], p[..., 1], p[..., 1]])
    ia = np.floor(a * TEXELS_PER_M).astype(np.int64) % TEX
    ib = np.floor(b * TEXELS_PER_M).astype(np.int64) % TEX
    img = tex[plane, ib, ia]
    shade = np.choose(plane, [1.0, 0.8, 0.9, 0.9, 0.7])[..., None]  # planes differ in brightness
    return img * shade, t


def render_frame(scene: Corridor, i: float, tex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i``: (image (H, W, 3) uint8, z-depth (H, W) float32 metres)."""
    w, h = scene.size
    R, c = scene.pose(i)
    K2 = scene.K.copy()
    K2[:2] *= 2
    K2[:2, 2] = (scene.K[:2, 2] + 0.5) * 2 - 0.5  # same camera at twice the resolution
    img, _ = _cast(K2, (2 * h, 2 * w), R, c, tex)
    img = img.reshape(h, 2, w, 2, 3).mean((1, 3))
    _, depth = _cast(scene.K, (h, w), R, c, None)
    return np.clip(img, 0, 255).astype(np.uint8), depth.astype(np.float32)


def render_depth(scene: Corridor, frames: list[int]) -> np.ndarray:
    """(N, H, W) float32 z-depth of the given source frames."""
    w, h = scene.size
    return np.stack([_cast(scene.K, (h, w), *scene.pose(i), None)[1] for i in frames]).astype(np.float32)


def render_corridor(path: str | Path, n_frames: int = 300, scene: Corridor | None = None, crf: int = 18) -> Corridor:
    """Encode ``n_frames`` at 10 FPS as H.264 (so grid frame k is source frame k); returns the scene."""
    scene = scene or Corridor()
    tex = scene.textures()
    w, h = scene.size
    with av.open(str(path), "w", options={"movflags": "faststart"}) as out:
        stream = out.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": str(crf), "preset": "veryfast", "g": str(2 * FPS)}
        for i in range(n_frames):
            img, _ = render_frame(scene, i, tex)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return scene


def write_fixture(folder: str | Path, n_frames: int = 300, video_id: str = "corridor01") -> tuple[Path, Corridor]:
    """Render the clip and a manifest beside it; returns (manifest path, scene)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scene = render_corridor(folder / f"{video_id}.mp4", n_frames)
    manifest = folder / "corridor.csv"
    with open(manifest, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["video_id", "path", "category", "subcategory", "trim_start_s", "trim_end_s"])
        wr.writerow([video_id, f"{video_id}.mp4", "natural", "corridor", 0, 0])
    return manifest, scene

