"""Shared fixtures: rendered videos and a loopback HTTP server that the real yt-dlp downloads from."""

from __future__ import annotations

import csv
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from tests.synth import render_video


class _Handler(SimpleHTTPRequestHandler):
    """Serves the fixture folder and records every request path.

    ``/truncated/<f>`` serves the first half of a file; ``/status/<code>/<anything>`` answers that HTTP code.
    """

    def log_message(self, *args) -> None:  # keep pytest output clean
        pass

    def do_GET(self) -> None:
        self.server.requests.append(self.path)
        if self.path.startswith("/status/"):
            self.send_error(int(self.path.split("/")[2]))
            return
        if self.path.startswith("/truncated/"):
            data = (Path(self.directory) / self.path.removeprefix("/truncated/")).read_bytes()
            data = data[: len(data) // 2]
            self.send_response(200)
            self.send_header("Content-Type", "video/mp4")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
            return
        super().do_GET()


class Server:
    def __init__(self, folder: Path):
        self.folder = folder
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(_Handler, directory=str(folder)))
        self.httpd.requests = []
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def url(self, name: str) -> str:
        return f"http://127.0.0.1:{self.httpd.server_port}/{name}"

    @property
    def requests(self) -> list[str]:
        return self.httpd.requests

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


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


def write_manifest(path: Path, rows: list[dict], columns: list[str] | None = None) -> Path:
    """Write a manifest CSV from dicts (columns default to the union of the keys, in first-seen order)."""
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path
