"""Shared fixtures: rendered videos and a loopback HTTP server that the real yt-dlp downloads from."""

from __future__ import annotations

import pytest

from kbr.eval.synth.clips import render_video
from tests.helpers import Server


@pytest.fixture(scope="session")
def videos(tmp_path_factory) -> dict:
    """Small clips rendered once per session: name -> Rendered (25, 30 FPS; a VFR one; a garbage file)."""
    folder = tmp_path_factory.mktemp("videos")
    out = {
        "v25": render_video(folder / "v25.mp4", fps=25, duration_s=40, gop=50, seed=1),
        "v30": render_video(folder / "v30.mp4", fps=30, duration_s=40, gop=60, seed=2),
    }
    (folder / "garbage.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 40)
    return out


@pytest.fixture()
def server(videos):
    srv = Server(next(iter(videos.values())).path.parent)
    yield srv
    srv.close()

