"""The second hostile round: outputs that would overwrite, swaps killed half-way, index builds killed at a rename."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from kbr.eval.synth.clips import render_video
from tests.helpers import REPO, curate, tables, write_manifest

FAST = ["--trim-s", "2", "--keep", "10", "--every", "25", "--split-gap", "5"]


def _images(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*.jpg"))}


def _strace(options: list[str], *args) -> subprocess.CompletedProcess:
    if shutil.which("strace") is None:
        pytest.skip("strace is not installed")
    cmd = ["strace", "-f", "-qq", *options, sys.executable, "-m", "kbr", "curate", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)


def _kill_at_rename(n: int, paths: list[Path], *args) -> subprocess.CompletedProcess:
    """Run ``kbr curate ARGS`` SIGKILLed on entering its `n`-th rename from one of `paths` (all: its thread's)."""
    where = [x for p in paths for x in ("-P", str(p))]
    return _strace(["-o", os.devnull, "-e", "trace=rename", "-e", f"inject=rename:signal=SIGKILL:when={n}", *where],
                   *args)


def _rename_number(log_dir: Path, target: str, *args) -> int:
    """Which rename of its thread ``kbr curate ARGS`` renames a file to `target` (a name ending) with: n for `when`."""
    log = log_dir / "renames.log"
    r = _strace(["-o", str(log), "-e", "trace=rename"], *args)
    assert r.returncode in (0, 1), r.stdout + r.stderr
    counts: dict[str, int] = {}
    for line in log.read_text().splitlines():
        tid, _, call = line.partition(" ")  # strace pads short ids: `465   rename(...`
        call = call.lstrip()
        if call.startswith("rename("):  # (under load strace may split a call: `rename("a", "b" <unfinished ...>`)
            counts[tid] = counts.get(tid, 0) + 1
            if (m := re.match(r'rename\("[^"]*", "([^"]*)"', call)) and m.group(1).endswith(target):
                return counts[tid]
    raise AssertionError(f"no rename to {target} (exit {r.returncode}):\n{r.stdout}{r.stderr}\n{log.read_text()}")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One 20-s clip curated by the real pipeline (its source copied, so a test may replace it)."""
    tmp = tmp_path_factory.mktemp("hostile")
    src = render_video(tmp / "clip.mp4", fps=25, duration_s=20, gop=50, seed=1).path
    manifest = write_manifest(tmp / "h.csv", [{"video_id": "a", "path": str(src), "category": "natural",
                                               "seq": "00001"}])
    res = curate("all", manifest, "--root", tmp / "d", *FAST)
    assert res.exit_code == 0, res.output
    return tmp, manifest, tmp / "d"


def _copy(built, tmp_path) -> tuple[Path, Path, Path]:
    """A private copy of the built dataset, its manifest and its source."""
    tmp, manifest, root = built
    shutil.copytree(tmp, tmp_path / "h", symlinks=True)
    src = tmp_path / "h" / "clip.mp4"
    m = write_manifest(tmp_path / "h" / "h.csv", [{"video_id": "a", "path": str(src), "category": "natural",
                                                    "seq": "00001"}])
    return m, tmp_path / "h" / "d", src


# -- check-splits --out never replaces a file ---------------------------------------------------------------------


def test_check_splits_out_never_replaces_a_file(built, tmp_path):
    _, _, root = built
    data = root / "h"
    pub = tmp_path / "pub"
    pub.mkdir()
    (pub / "val_files.txt").write_text("00001 0000000001\n")
    index = data / "index" / "videos.parquet"
    before = index.read_bytes()
    res = curate("check-splits", data, pub, "--out", index)
    assert res.exit_code == 2 and "already exists" in res.output and len(res.output.strip().splitlines()) == 1
    assert index.read_bytes() == before
    (tmp_path / "file").write_text("x")
    for out in (tmp_path, "", tmp_path / "file" / "r.json"):
        res = curate("check-splits", data, pub, "--out", out)
        assert res.exit_code == 2, (out, res.output)
        assert res.output.startswith("error: --out") and len(res.output.strip().splitlines()) == 1
    res = curate("check-splits", data, pub, "--out", tmp_path / "new" / "r.json")
    assert res.exit_code in (0, 1) and json.loads((tmp_path / "new" / "r.json").read_text())["kind"] == "slowtv"


# -- a non-ok result never replaces a complete extraction -------------------------------------------------------


def test_a_shorter_valid_replacement_keeps_the_curated_frames(built, tmp_path):
    m, root, src = _copy(built, tmp_path)
    images = _images(root / "h" / "frames" / "a")
    assert images
    render_video(src, fps=25, duration_s=3, gop=50, seed=3)  # valid, but shorter than both trims
    res = curate("all", m, "--root", root)
    assert res.exit_code == 1, res.output
    vt, ft = tables(root, "h")
    assert vt.column("status").to_pylist() == ["too_short"]
    assert f"the {len(images)} frames extracted earlier are kept in frames/a" in vt.column("error")[0].as_py()
    assert _images(root / "h" / "frames" / "a") == images


# -- an interrupted swap is finished (or undone) from what is on disk, never deleted ----------------------------


@pytest.mark.parametrize("n", [1, 2])
def test_a_swap_killed_at_each_rename_loses_no_copy(built, tmp_path, n):
    m, root, src = _copy(built, tmp_path)
    frames = root / "h" / "frames"
    old = _images(frames / "a")
    opts = ["--trim-s", "2", "--keep", "8", "--every", "25", "--split-gap", "5", "--force"]
    res = _kill_at_rename(n, [frames / "a", frames / ".tmp-a"], "all", m, "--root", root, *opts)
    assert res.returncode in (137, -9), res.stderr[-2000:]
    assert (frames / ".tmp-old-a").exists() == (n == 2) and (frames / "a").exists() == (n == 1)
    src.unlink()  # the source is gone: what is under frames/ is the only copy
    res = curate("index", m, "--root", root)
    assert res.exit_code == 0, res.output
    vt, ft = tables(root, "h")
    assert vt.column("status").to_pylist() == ["ok"] and ft.num_rows > 0
    assert sorted(p.name for p in frames.iterdir() if p.name.startswith(".tmp-old")) == []
    now = _images(frames / "a")
    if n == 1:  # killed before the old folder moved: the old frames stay
        assert now == old and ft.num_rows == len(old)
    else:  # the staged copy was complete: rolled forward (keep 8 of 25)
        assert ft.num_rows == len(now) and len(now) < len(old)
    assert sorted(ft.column("path").to_pylist()) == sorted(f"h/frames/a/{k}" for k in now)


# -- config.json belongs to its build ---------------------------------------------------------------------------


def test_a_build_killed_at_the_config_rename_keeps_tables_and_split_together(built, tmp_path):
    from kbr.curate.index import index_problem

    m2, root2, _ = _copy(built, tmp_path / "trace")
    n = _rename_number(tmp_path, "index/config.json", "index", m2, "--root", root2, "--val-frac", "0.5")
    m, root, _ = _copy(built, tmp_path)
    index = root / "h" / "index"
    res = _kill_at_rename(n, [], "index", m, "--root", root, "--val-frac", "0.5")
    assert res.returncode in (137, -9), res.stderr[-2000:]
    split = pq.read_table(index / "frames.parquet").column("split").to_pylist()
    assert index_problem(root, "h") is not None  # config.json is of the build before
    res = curate("verify", root / "h")
    assert "all good" not in res.output or "rebuilt" in res.output
    assert index_problem(root, "h") is None
    assert curate("index", m, "--root", root).exit_code == 0
    assert pq.read_table(index / "frames.parquet").column("split").to_pylist() == split
    assert json.loads((index / "config.json").read_text())["val_frac"] == 0.5
