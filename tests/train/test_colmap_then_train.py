"""pycolmap, then training, in one process (issue 13, item 8).

A notebook or a test session may run the COLMAP intrinsics stage (native code: Ceres, glog, its own libgomp) and
then train in the same Python process. Whatever the mapping leaves behind in the process must not change
training. Two fresh processes launched by the test train ``tiny`` on the same small dataset with the same seed;
one first renders a room (eval/synth/room.py) and runs the real `curate.intrinsics.estimate.estimate_video` on
it. The mapping must succeed, the process-wide state it could touch (environment, locale, floating-point
environment, thread counts, RNGs, signal handlers, standard streams) must read the same before and after it,
and the two trainings must agree to the last bit: every logged loss and statistic, and the trained depth net.
The data loader runs one worker, so the fork of a process that has run COLMAP is covered too.
"""

from __future__ import annotations

import hashlib
import json
import locale
import math
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
STEPS = 6  # 4 batches an epoch in `tiny_cfg`: crosses an epoch end, so validation runs too


def float_env() -> dict:
    """What the calling thread's floating-point environment does (flush-to-zero, denormals-are-zero, rounding).

    Read from arithmetic rather than from the MXCSR register, so it holds on any processor.
    """
    sub = np.array([1e-38], np.float32) * np.float32(1e-3)  # a subnormal result: 0 under flush-to-zero
    thirds = np.array([1.0, -1.0], np.float32) / np.float32(3)  # the last bit of each depends on the rounding mode
    # float64 subnormals are kept as a bool: under denormals-are-zero a comparison would read one as 0
    return {"subnormal_result": float(sub[0]), "subnormal_input": float((sub * np.float32(1e3))[0]),
            "rounding": thirds.tolist(), "py_subnormal": sys.float_info.min / 4 > 0}


def process_state() -> dict:
    """Process-wide state a native library could change, as comparable values."""
    import torch

    def digest(x) -> str:
        return hashlib.sha256(x if isinstance(x, bytes) else repr(x).encode()).hexdigest()[:16]

    return {"env": dict(os.environ), "locale": locale.setlocale(locale.LC_ALL),
            "numeric": (locale.localeconv()["decimal_point"], f"{1.5:.2f}", float("2.5")),
            "float_env": float_env(), "torch_subnormal": float(torch.tensor([1e-38]).mul(1e-3).item()),
            "torch_threads": (torch.get_num_threads(), torch.get_num_interop_threads()),
            "rng": (digest(random.getstate()), digest(np.random.get_state()[1].tobytes()),
                    digest(torch.get_rng_state().numpy().tobytes())),
            "signals": {s.name: repr(signal.getsignal(s)) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD,
                                                                   signal.SIGPIPE)},
            "stdio": [(os.fstat(fd).st_dev, os.fstat(fd).st_ino) for fd in (0, 1, 2)],
            "cwd": os.getcwd()}


def map_room(folder: Path) -> dict:
    """Render a small room with a known camera and run the real COLMAP intrinsics stage on it."""
    from kbr.curate.intrinsics.estimate import IntrinsicsParams, IntrinsicsTask, estimate_video, read_frames
    from kbr.eval.synth.room import render_room

    room = render_room(folder, n_frames=30, size=(320, 180), f=250.0, segment_len=30)
    rows, w, h = read_frames(room.root, room.dataset, room.video_id)
    params = IntrinsicsParams(n_frames=30, min_frames=10, min_registered=10)
    return estimate_video(IntrinsicsTask(room.video_id, room.root, room.dataset, rows, w, h, None, params))


def child(mode: str, tmp: Path) -> dict:
    """One fresh process: optionally COLMAP, then a short `tiny` training. Returns what the test compares."""
    import torch

    from kbr.train.export import load_depth_net
    from kbr.train.trainer import fit
    from tests.helpers import make_dataset, tiny_cfg

    torch.ones(1 << 20).sum()  # torch's thread pool exists before COLMAP runs, as in a test session
    out = {"mode": mode}
    if mode == "colmap":
        before = process_state()
        r = map_room(tmp / "room")
        after = process_state()
        out["colmap"] = {"status": r["status"], "error": r["error"], "fx": r["fx"]}
        out["changed"] = {k: [str(before[k])[:300], str(after[k])[:300]] for k in before if before[k] != after[k]}
    data = make_dataset(tmp / "data", "mini")
    cfg = tiny_cfg(**{"data.workers": 1})
    summary = fit(cfg, [data], tmp / "run", device="cpu", max_steps=STEPS, progress=False)
    out["log"] = [{k: v for k, v in json.loads(line).items() if k not in ("time_s", "samples_per_s", "data_wait")}
                  for line in (tmp / "run" / "log.jsonl").read_text().splitlines()]
    net = load_depth_net(tmp / "run" / "last.pt")
    h = hashlib.sha256()
    for name, t in sorted(net.state_dict().items()):
        h.update(name.encode() + t.detach().cpu().contiguous().numpy().tobytes())
    out["weights"], out["steps"], out["skipped"] = h.hexdigest(), summary["steps"], summary["skipped"]
    return out


def run_child(mode: str, tmp: Path) -> dict:
    tmp.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run([sys.executable, "-m", "tests.train.test_colmap_then_train", mode, str(tmp)], cwd=REPO,
                          capture_output=True, text=True, timeout=1200, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_training_after_pycolmap_is_bit_identical_to_a_fresh_process(tmp_path):
    pytest.importorskip("pycolmap")
    fresh = run_child("fresh", tmp_path / "fresh")
    after = run_child("colmap", tmp_path / "colmap")
    assert after["colmap"]["status"] == "ok", after["colmap"]["error"]
    assert after["colmap"]["fx"] == pytest.approx(250.0, rel=0.03)
    assert after["changed"] == {}, f"COLMAP changed process state: {after['changed']}"
    losses = [r["loss"] for r in fresh["log"] if "loss" in r]
    assert fresh["steps"] == STEPS and fresh["skipped"] == 0 and len(losses) == STEPS
    assert all(math.isfinite(x) for x in losses) and any("val_loss" in r for r in fresh["log"])
    print(f"losses fresh {losses}\nlosses after COLMAP {[r['loss'] for r in after['log'] if 'loss' in r]}")
    assert after["log"] == fresh["log"]  # every logged float, to the last bit
    assert after["weights"] == fresh["weights"]


if __name__ == "__main__":
    print(json.dumps(child(sys.argv[1], Path(sys.argv[2]))))
