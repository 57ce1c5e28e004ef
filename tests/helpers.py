"""Plain helpers shared by test modules, conftest files and the benchmarks (fixtures stay in the conftests).

- manifests and the loopback HTTP server the real yt-dlp downloads from: ``write_manifest``, ``Server``;
- the curate pipeline in-process: ``REPO``, ``FAST``, ``curate``, ``url_rows``, ``tables``;
- the executor tests' process helpers: ``holders``, ``cmdline``, ``kill_worker``, ``same_index``;
- the download limiter's start counting: ``max_in_window``;
- small curated datasets and configs for the train tests: ``make_dataset``, ``tiny_cfg``;
- benchmark files for the eval converters: ``write_png16``, ``write_rgb``.

Project imports (curate, train, eval) and pyarrow stay inside the functions, so importing this module needs
numpy and Pillow only.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import threading
import time
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
FAST = ["--trim-s", "2", "--keep", "10", "--every", "25", "--retries", "0", "--split-gap", "5"]


# -- manifests and the loopback server ------------------------------------------------------------------------


def write_manifest(path: Path, rows: list[dict], columns: list[str] | None = None) -> Path:
    """Write a manifest CSV from dicts (columns default to the union of the keys, in first-seen order)."""
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path


class _Handler(SimpleHTTPRequestHandler):
    """Serves the fixture folder and records every request path.

    ``/truncated/<f>`` serves the first half of a file; ``/status/<code>/<anything>`` answers that HTTP code;
    ``/redirect/<host>/<path>`` answers 302 to ``http://<host>/<path>``.
    """

    def log_message(self, *args) -> None:  # keep pytest output clean
        pass

    def do_GET(self) -> None:
        self.server.requests.append(self.path)
        if self.path.startswith("/status/"):
            self.send_error(int(self.path.split("/")[2]))
            return
        if self.path.startswith("/redirect/"):
            self.send_response(302)
            self.send_header("Location", "http://" + unquote(self.path.removeprefix("/redirect/")))
            self.send_header("Content-Length", "0")
            self.end_headers()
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


# -- the curate pipeline in-process ---------------------------------------------------------------------------


def curate(*args: str) -> object:
    from typer.testing import CliRunner

    from kbr.curate.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def url_rows(server, names: dict[str, str]) -> list[dict]:
    return [{"video_id": vid, "url": server.url(name), "category": "natural" if i % 2 == 0 else "driving",
             "subcategory": ""} for i, (vid, name) in enumerate(names.items())]


def tables(root: Path, dataset: str):
    import pyarrow.parquet as pq

    idx = root / dataset / "index"
    return pq.read_table(idx / "videos.parquet"), pq.read_table(idx / "frames.parquet")


# -- the executor tests: find and kill the worker decoding a video; compare two runs' indexes ----------------


def holders(path: Path) -> list[int]:
    """Pids of the processes that have `path` open."""
    target, pids = str(path.resolve()), []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") == target for fd in os.listdir(f"/proc/{pid}/fd")):
                pids.append(int(pid))
        except OSError:
            continue
    return pids


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def kill_worker(proc: subprocess.Popen, video: Path, frames_dir: Path, after_images: int = 20,
                marker: str = "ray::") -> int:
    """SIGKILL the process decoding `video` once it has written `after_images` images (mid-video).

    The process must be a worker (its command line holds `marker`), never the driver `proc` itself.
    """
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        try:
            written = len(list(frames_dir.rglob("*.jpg")))
        except OSError:  # the folder went while it was listed (a killed run's staging folder swept, or swapped in)
            written = 0
        if written >= after_images:
            workers = [p for p in holders(video) if p not in (os.getpid(), proc.pid)]
            if workers:
                assert marker in cmdline(workers[0]), cmdline(workers[0])
                os.kill(workers[0], signal.SIGKILL)
                return workers[0]
        time.sleep(0.01)
    raise AssertionError("the video finished before its worker could be killed")


def same_index(root_a: Path, root_b: Path, dataset: str, names=("videos", "frames")) -> None:
    """The Parquet tables under two roots are equal, up to the root itself inside error texts."""
    import pyarrow.parquet as pq

    for name in names:
        a = pq.read_table(root_a / dataset / "index" / f"{name}.parquet")
        b = pq.read_table(root_b / dataset / "index" / f"{name}.parquet")
        assert a.schema.equals(b.schema) and a.num_rows == b.num_rows, name
        if not a.equals(b):
            rows_a = [json.dumps(r, default=str).replace(str(root_a), "<root>") for r in a.to_pylist()]
            rows_b = [json.dumps(r, default=str).replace(str(root_b), "<root>") for r in b.to_pylist()]
            diff = [(x, y) for x, y in zip(rows_a, rows_b) if x != y]
            assert not diff, f"{name}.parquet differs: {diff[:2]}"


# -- the download limiter ------------------------------------------------------------------------------------


def max_in_window(starts: list[float], window: float) -> int:
    """The most starts inside any half-open interval [t, t + window)."""
    starts = sorted(starts)
    return max(sum(1 for u in starts[i:] if u < t + window) for i, t in enumerate(starts))


# -- the train tests: small hand-made curated datasets (images + frames.parquet) -----------------------------


def make_dataset(root: Path, name: str, *, videos: int = 2, segments: int = 2, per_segment: int = 12,
                 size: tuple[int, int] = (64, 48), category: str = "natural", K: bool = True,
                 val_last: int = 4, gap: int = 1, missing: tuple[int, ...] = ()) -> Path:
    """Write ``root/name/{frames,index}``: frames on a SlowTV-like grid (segment s holds s * 100 + j).

    Per video, the last ``val_last`` frames are val, the ``gap`` before them gap. Frames whose index within
    a segment is in ``missing`` are left out (to exercise missing supports). Returns ``root/name``.
    """
    import pyarrow as pa

    from kbr.curate.index import FRAMES, write_table
    from kbr.eval.synth.clips import texture

    w, h = size
    rows = []
    for v in range(videos):
        vid = f"{name}_v{v}"
        tex = texture(w + 4 * per_segment * segments, h + 8, seed=v)
        frames = [(s, s * 100 + j, j) for s in range(segments) for j in range(per_segment) if j not in missing]
        n = len(frames)
        for i, (s, f, j) in enumerate(frames):
            split = "val" if i >= n - val_last else "gap" if i >= n - val_last - gap else "train"
            rel = f"{name}/frames/{vid}/{s:04d}/{f:07d}.png"
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            x = 4 * (s * per_segment + j)
            Image.fromarray(np.ascontiguousarray(tex[4:4 + h, x:x + w])).save(p)
            rows.append({"dataset": name, "video_id": vid, "category": category, "subcategory": "", "segment": s,
                         "frame": f, "time_s": f / 10, "path": rel, "width": w, "height": h, "split": split,
                         "fx": 0.8 * w if K else None, "fy": 0.8 * w if K else None,
                         "cx": w / 2 if K else None, "cy": h / 2 if K else None})
    write_table(pa.Table.from_pylist(rows, schema=FRAMES), root / name / "index" / "frames.parquet")
    return root / name


def tiny_cfg(**over):
    """The ``tiny`` config shrunk for unit tests: batch 2, 8 images an epoch, no workers."""
    from kbr.train.config import load_config

    sets = ["data.batch_size=2", "data.workers=0", "data.size=[48, 64]", "data.n_per_epoch={default: 8}",
            "data.val_batches=1", "train.ckpt_every=2", "train.log_every=1", "optim.warmup_steps=2"]
    sets += [f"{k}={v}" for k, v in over.items()]
    return load_config("tiny", sets)


def train_cli(*args):
    """``kbr train fit ARGS`` in this process (typer's CliRunner); its result (``exit_code``, ``output``)."""
    from typer.testing import CliRunner

    from kbr.train.cli import app

    return CliRunner().invoke(app, ["fit", *map(str, args)])


def one_error_line(r) -> str:
    """The one ``error:`` line of an exit-2 CLI run (it ends the output; no traceback)."""
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert "Traceback" not in r.output and [x for x in lines if x.startswith("error: ")] == lines[-1:], r.output
    return lines[-1]


# -- the eval converters' fixture files ----------------------------------------------------------------------


def write_png16(path, depth: np.ndarray, scale: float) -> None:
    """A uint16 depth PNG (``value = depth * scale``), as KITTI and TUM store them."""
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(depth * scale).astype(np.uint16)).save(path)


def write_rgb(path, hw, seed: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.random.default_rng(seed).integers(0, 255, (*hw, 3), dtype=np.uint8)).save(path)


# -- the download tests: a loopback server that wants a cookie ---------------------------------------------


COOKIE = ("kbr_session", "s3cr3t-7f4e1c9a")  # (name, value) the cookie server requires


class _CookieHandler(_Handler):
    """Like `_Handler`, but refuses (403) a request without the ``COOKIE`` and sets another cookie on every
    answer, so a downloader's cookie jar changes while it downloads."""

    def do_GET(self) -> None:
        if "=".join(COOKIE) not in (self.headers.get("Cookie") or ""):
            self.server.requests.append(self.path)
            self.send_error(403)
            return
        super().do_GET()

    def end_headers(self) -> None:
        self.send_header("Set-Cookie", "kbr_seen=1; Path=/; Max-Age=3600")
        super().end_headers()


class CookieServer(Server):
    """A `Server` whose files are served only to a client that sends ``COOKIE``."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(_CookieHandler, directory=str(folder)))
        self.httpd.requests = []
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()


def write_cookies(path: Path, host: str = "127.0.0.1") -> Path:
    """A Netscape cookies file (as browser exporters write it) holding ``COOKIE`` for `host`."""
    name, value = COOKIE
    path.write_text("# Netscape HTTP Cookie File\n# exported by a browser extension\n\n"
                    f"{host}\tFALSE\t/\tFALSE\t4102444800\t{name}\t{value}\n")
    return path
