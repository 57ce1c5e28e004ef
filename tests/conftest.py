"""Shared fixtures: rendered videos and a loopback HTTP server that the real yt-dlp downloads from."""

from __future__ import annotations

import os

# On pytest-xdist workers (make test: -n $(JOBS)), each worker and the processes it starts run one OpenMP/BLAS
# thread. Two workers of two threads each on two cores spin-wait on each other: measured side by side on this
# machine, tests/train/test_{trainer,chunking,monitor}.py took 3m29s (user 6m27s) with torch's default threads
# and 1m04s (user 1m31s) with one. Set here, before anything imports torch, numpy or pycolmap.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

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

