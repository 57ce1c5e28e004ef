"""Fixtures of the executor tests."""

from __future__ import annotations

import pytest

from kbr.eval.synth.clips import render_video
from tests.helpers import url_rows, write_manifest


@pytest.fixture(scope="session")
def long_clips(videos) -> list:
    """Two 90-s clips rendered once per session beside the short ones (the server's folder): [long1, long2]."""
    folder = next(iter(videos.values())).path.parent
    return [render_video(folder / f"{name}.mp4", fps=30, duration_s=90, size=(480, 272), gop=60, seed=7)
            for name in ("long1", "long2")]


@pytest.fixture()
def long_videos(server, tmp_path, long_clips):
    """A manifest of the two long clips, served over loopback HTTP."""
    return write_manifest(tmp_path / "k.csv", url_rows(server, {"l1": "long1.mp4", "l2": "long2.mp4"}))
