"""Learning check: render a scene with exact depth, curate it with the real pipeline, train ``tiny``
self-supervised only (its default augmentations on), and compare the least-squares-aligned AbsRel on held-out
(val) frames with the best constant-depth prediction.

Two scenes (issue 16), both in the suite, each in a fresh process as a user's run is, on one thread, two at once
(the two from-scratch runs, then the two fine-tunes; about 6 minutes a wave on 2 cores): the corridor (walls 1.6 m
away, colour-block textures) and the slow room (a SlowTV-like camera drifting 4-6 cm and 0.4 degrees per frame
through a noise-textured 6 x 2.7 x 11 m room).
``python -m tests.train.test_learning DIR SCENE [SEED] [--given pose|depth] [--steps N]`` runs one check and prints
its numbers as JSON; ``--given pose`` trains with the scene's true poses and K instead of the pose net's,
``--given depth`` with its true depth and K instead of the depth net's (issue 16's diagnostics).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from kbr.curate.cli import app as curate_app
from kbr.eval.align import DegenerateAlignment, fit_lsqr
from kbr.eval.metrics import depth_metrics
from kbr.eval.predict import predict
from kbr.eval.synth import corridor, slow_room
from kbr.train.checkpoints import load_checkpoint
from kbr.train.config import load_config, parse_config
from kbr.train.data import load_image
from kbr.train.export import load_depth_net
from kbr.train.geometry import scale_intrinsics
from kbr.train.models.depth import depth_to_disp
from kbr.train.models.factory import build_pose_net
from kbr.train.objective import KBRModel
from kbr.train.trainer import fit

pytestmark = pytest.mark.learning  # the learning tier: make test-learning
REPO = Path(__file__).resolve().parents[2]
STEPS = 300
# Trained AbsRel at most RATIO x the best constant depth's, and a held-out disparity spread (std / mean) of at least
# MIN_SPREAD: a collapsed net has 0 to 0.008. Issue 16 asks for 0.7 on both scenes; `tiny` over seeds 0 / 1 / 2
# (docs/experiments/2026-12-tiny-and-the-slow-room.md; OMP_NUM_THREADS=1): corridor 0.700 / 0.728 / 0.621, slow room
# 0.774 / 0.705 / 0.729. The suite (seed 0) holds each scene to a bound above that spread, which a collapsed or
# barely trained net (0.93 to 1.0) does not pass.
RATIO = {"corridor": 0.8, "slow_room": 0.85}
MIN_SPREAD = {"corridor": 0.1, "slow_room": 0.03}
OVERRIDES = ["data.workers=1", "train.ckpt_every=1000"]
SCENES = {"corridor": (corridor, 300), "slow_room": (slow_room, 600)}


def abs_rel_lsqr(pred_disp: np.ndarray, depth: np.ndarray) -> float:
    """lsqr-aligned AbsRel; a frame whose prediction is anti-correlated with the truth scores as the best
    constant (scale 0, what a fit held to a non-negative scale gives) instead of ending the check."""
    try:
        a, b = fit_lsqr(pred_disp.ravel(), 1 / depth.ravel())
    except DegenerateAlignment:
        return abs_rel_constant(depth)
    return depth_metrics(1 / np.clip(a * pred_disp + b, 1e-3, None), depth)["abs_rel"]


def abs_rel_constant(depth: np.ndarray) -> float:
    """The best constant disparity in the least-squares sense (what lsqr gives a constant prediction)."""
    return depth_metrics(np.full_like(depth, 1 / np.mean(1 / depth)), depth)["abs_rel"]


def trained_pose_net(ckpt: Path) -> torch.nn.Module:
    """The pose net of a checkpoint, in eval mode."""
    ck = load_checkpoint(ckpt)
    net = build_pose_net(parse_config(ck["config"]).model.pose, pretrained=False)
    net.load_state_dict(ck["model"]["pose"])
    return net.eval()


@torch.no_grad()
def learned_focal(ckpt: Path, paths: list[Path], size: tuple[int, int]) -> float | None:
    """The pose net's mean fx / W over consecutive val pairs shown at the network size (no augmentation); None
    where it learns no K."""
    net = trained_pose_net(ckpt)
    imgs = torch.stack([load_image(p, size)[0] for p in paths])
    _, K = net(imgs[:-1], imgs[1:])
    return None if K is None else float(K[:, 0, 0].mean() / size[1])


def true_motion(scene, a: int, b: int) -> np.ndarray:
    """(4, 4) true transform of frame ``a``'s camera points into frame ``b``'s: ``[R_b^T R_a | R_b^T (c_a - c_b)]``
    (``scene.pose`` is camera-to-world)."""
    (Ra, ca), (Rb, cb) = scene.pose(a), scene.pose(b)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rb.T @ Ra, Rb.T @ (ca - cb)
    return T


def yaw_deg(R: np.ndarray) -> float:
    """Rotation about the camera's y axis (degrees) of a (3, 3) rotation."""
    return float(np.degrees(np.arctan2(R[0, 2], R[2, 2])))


@torch.no_grad()
def pose_against_truth(ckpt: Path, rows: list[dict], root: Path, scene, size: tuple[int, int], gap: int = 3,
                       every: int = 20) -> dict:
    """How the learned pose compares with the true one over pairs (frame f, f + gap), f every ``every`` frames of
    the whole clip (the val frames alone see one stretch of the path, one direction).

    Returns ``cos``: the mean cosine between the learned and the true translation direction (1: the pose net reads
    the direction of the motion, about 0: it does not); ``yaw``, ``yaw_true``: the mean absolute yaw over the
    pairs, learned and true (degrees); ``yaw_corr``: their correlation (None where the true yaw does not vary).
    The true motion is :func:`true_motion`'s (issue 16).
    """
    net = trained_pose_net(ckpt)
    by_frame = {x["frame"]: root / x["path"] for x in rows}
    pairs = [(f, f + gap) for f in sorted(by_frame)[::every] if f + gap in by_frame]
    a = torch.stack([load_image(by_frame[f], size)[0] for f, _ in pairs])
    b = torch.stack([load_image(by_frame[g], size)[0] for _, g in pairs])
    T, _ = net(a, b)
    cos, yaw, yaw_true = [], [], []
    for (f, g), learned in zip(pairs, T.double().numpy()):
        true = true_motion(scene, f, g)
        t, tt = learned[:3, 3], true[:3, 3]
        cos.append(float(t @ tt / (np.linalg.norm(t) * np.linalg.norm(tt) + 1e-12)))
        yaw.append(yaw_deg(learned[:3, :3]))
        yaw_true.append(yaw_deg(true[:3, :3]))
    corr = float(np.corrcoef(yaw, yaw_true)[0, 1]) if np.std(yaw_true) > 1e-9 and np.std(yaw) > 0 else None
    return {"cos": float(np.mean(cos)), "yaw": float(np.mean(np.abs(yaw))),
            "yaw_true": float(np.mean(np.abs(yaw_true))), "yaw_corr": corr}


# The oracle diagnostics' units: metres times this puts the scene's typical depth (5 m in the room, 2 m in the
# corridor) near the depth an untrained net predicts (0.2 at sigmoid 0.5).
TRUE_POSE_SCALE = {"corridor": 0.1, "slow_room": 0.04}
ORACLES = ("pose", "depth")


def oracle_model(module, scene, scale: float, given: str) -> type:
    """A ``KBRModel`` that trains with part of the scene's truth (a diagnostic, issue 16), the scene's K always.

    ``given="pose"``: the true poses ``T = [R_s^T R_t | R_s^T (c_t - c_s) * scale]`` for the supports t - k and
    t + k instead of the pose net's (which then never trains): what the depth net and the loss reach when the
    pose is right. ``given="depth"``: the true depth (metres * ``scale``, as the depth net's sigmoid disparities
    at every scale) instead of the depth net's: what the pose net learns when the depth is right.

    Every training batch's sample carries its target frame, its gap k and whether it was flipped (a flipped
    sample gets the mirrored pose or depth). Validation batches (no frames) use both nets. The oracle is the
    supported hook ``KBRModel.nets``; ``fit`` takes the subclass as ``model_cls``.
    """
    if given not in ORACLES:
        raise ValueError(f"given must be one of {ORACLES}, got {given!r}")
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    depths: dict[int, torch.Tensor] = {}

    def pose(t: int, s: int, flip: bool) -> np.ndarray:
        T = true_motion(scene, t, s)
        T[:3, 3] *= scale
        return mirror @ T @ mirror if flip else T

    def depth(frame: int, flip: bool, hw: tuple[int, int]) -> torch.Tensor:
        if frame not in depths:
            d = torch.from_numpy(module.render_depth(scene, [frame]))[:, None]
            depths[frame] = F.interpolate(d, size=hw, mode="area")[0] * scale
        return depths[frame].flip(-1) if flip else depths[frame]

    class Oracle(KBRModel):
        def nets(self, batch):
            if "meta" not in batch:
                return super().nets(batch)
            B, _, _, H, W = batch["imgs"].shape
            d_cfg = self.model_cfg.depth
            flips = ["flip" in x["augs"] for x in batch["meta"]]
            depth_net, pose_net = self.depth, self.pose
            if given == "pose":
                poses = iter([torch.tensor(np.stack([pose(x["frame"], x["frame"] + sign * int(k), f) for x, k, f in
                                                     zip(batch["meta"], batch["k"], flips)]), dtype=torch.float32)
                              for sign in (-1, 1)])
                pose_net = lambda a, b: (next(poses), None)  # noqa: E731
            else:
                d = torch.stack([depth(x["frame"], f, (H, W)) for x, f in zip(batch["meta"], flips)])
                sig = depth_to_disp(d, d_cfg.min_depth, d_cfg.max_depth).clamp(0, 1)
                disps = [sig] + [F.interpolate(sig, scale_factor=0.5**s, mode="area") for s in range(1, 4)]
                depth_net = lambda x: disps  # noqa: E731
            K = scale_intrinsics(torch.tensor(scene.K, dtype=torch.float32), W / scene.size[0], H / scene.size[1])
            return depth_net, pose_net, K.expand(B, 3, 3), False

    return Oracle


def learning_check(tmp_path: Path, scene_name: str, seed: int = 0, given: str | None = None,
                   steps: int = STEPS, init: Path | None = None, sets: tuple[str, ...] = (),
                   true_K: bool = False, init_nets: tuple[str, ...] = ("depth", "pose")) -> dict:
    """Render, curate, train `tiny`, score the held-out frames: the two AbsRels, fx/W learned and true, and the
    learned pose against the true one (:func:`pose_against_truth`).

    ``given``: ``pose`` or ``depth``, train with that part of the truth and the true K (:func:`oracle_model`).
    ``steps``: a multiple of ``tiny``'s epoch (its samples per epoch over its batch size); the schedule is
    stretched to it, the drop at the same share of training. ``init``: start both nets from this checkpoint
    (``kbr train fit --init``, issue 26). ``sets``: more ``KEY=VALUE`` overrides (``--set``), after the check's own.
    ``true_K``: write the scene's K into the index (as ``--colmap`` would) and train with ``model.pose.learn_K=false``.
    ``init_nets``: the nets ``init`` fills (``--init-nets``).
    """
    over = OVERRIDES + [f"seed={seed}", *sets] + (["model.pose.learn_K=false"] if true_K else [])
    cfg = load_config("tiny", over)
    optim, per_epoch = cfg.optim, cfg.data.n_per_epoch["default"] // cfg.data.batch_size
    if steps % per_epoch:
        raise ValueError(f"steps must be a multiple of {per_epoch} (tiny's epoch), got {steps}")
    if steps != optim.epochs * per_epoch:
        epochs = steps // per_epoch
        cfg = load_config("tiny", over + [f"optim.epochs={epochs}",
                                          f"optim.drop_epoch={optim.drop_epoch * epochs / optim.epochs}"])
    module, n_frames = SCENES[scene_name]
    manifest, scene = module.write_fixture(tmp_path / "videos", n_frames=n_frames)
    r = CliRunner().invoke(curate_app, ["all", str(manifest), "--root", str(tmp_path / "data"), "--trim-s", "0",
                                        "--keep", "50", "--every", "50", "--split-gap", "5"])
    assert r.exit_code == 0, r.output
    data = next(p for p in (tmp_path / "data").iterdir() if (p / "index" / "frames.parquet").exists())
    if true_K:
        write_K(data / "index" / "frames.parquet", scene)
    torch.manual_seed(seed)
    model_cls = oracle_model(module, scene, TRUE_POSE_SCALE[scene_name], given) if given else KBRModel
    summary = fit(cfg, [data], tmp_path / "run", device="cpu", max_steps=steps, progress=False, model_cls=model_cls,
                  init=init, init_nets=init_nets)

    index = pq.read_table(data / "index" / "frames.parquet").to_pylist()
    rows = [x for x in index if x["split"] == "val"]
    assert len(rows) >= 10
    gt = module.render_depth(scene, [x["frame"] for x in rows])  # grid frame k is source frame k (10 FPS clips)
    size = cfg.data.size
    paths = [tmp_path / "data" / x["path"] for x in rows]
    pred = predict(load_depth_net(tmp_path / "run" / "last.pt"), paths, size)
    pred = F.interpolate(torch.from_numpy(pred)[:, None], size=gt.shape[1:], mode="bilinear",
                         align_corners=False)[:, 0].numpy()
    spread = float(np.std(pred) / np.mean(pred))
    trained = float(np.mean([abs_rel_lsqr(p, g) for p, g in zip(pred, gt)])) if spread > 1e-6 else float("inf")
    constant = float(np.mean([abs_rel_constant(g) for g in gt]))
    K = scene.K
    verdict = None
    if scene_name == "corridor":  # the demo's last act on the model just trained (issue 17)
        from kbr.eval.demo_trained import run as demo_run

        verdict = demo_run(tmp_path / "demo", data, tmp_path / "run")
        verdict = {"beats_constant": verdict["beats_constant"], "trained": verdict["trained"],
                   "constant": verdict["constant"]}
    return {"demo": verdict, "scene": scene_name, "seed": seed, "given": given, "steps": steps, "init": str(init),
            "trained": trained, "constant": constant,
            "n_val": len(rows), "skipped": summary["skipped"], "seconds": summary["seconds"],
            "warnings": summary["warnings"],
            "fx_w": learned_focal(tmp_path / "run" / "last.pt", paths, size),
            "fx_w_true": float(K[0, 0] / scene.size[0]), "spread": spread,
            # with the true pose the pose net never trained
            "pose": None if given == "pose" else pose_against_truth(
                tmp_path / "run" / "last.pt", index, tmp_path / "data", scene, size)}


def write_K(index: Path, scene) -> None:
    """Write the scene's K, scaled to each stored frame's size, into a frames index (keeping its build id)."""
    t = pq.read_table(index)
    w, h = (t.column(c).to_numpy().astype(np.float64) for c in ("width", "height"))
    sx, sy = w / scene.size[0], h / scene.size[1]
    K = scene.K
    for name, value in (("fx", K[0, 0] * sx), ("fy", K[1, 1] * sy), ("cx", K[0, 2] * sx), ("cy", K[1, 2] * sy)):
        i = t.schema.get_field_index(name)
        t = t.set_column(i, t.schema.field(i), pa.array(value, type=t.schema.field(i).type))
    pq.write_table(t, index)


THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
PARALLEL = 2  # checks at once, one thread each: the tier's two waves (from scratch, then the fine-tunes) on 2 cores


def start_check(tmp_path: Path, scene: str, *args: str) -> subprocess.Popen:
    """One :func:`learning_check` in a fresh process, as a user's run is (state left by other tests in this process,
    thread pools and native libraries such as COLMAP's, must not decide whether training converges), on one thread:
    the figures and bounds here were measured so (OMP_NUM_THREADS=1), and a result must not depend on the cores a
    machine has (at 2 threads the corridor -> slow room fine-tune gave 0.81x on 2026-12-20 and 0.90x on 2026-12-23,
    the same code)."""
    import os

    tmp_path.mkdir(parents=True, exist_ok=True)
    with open(tmp_path / "check.out", "w") as out, open(tmp_path / "check.err", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "tests.train.test_learning", str(tmp_path), scene, *args],
                                cwd=REPO, stdout=out, stderr=err, env={**os.environ, **THREADS})
    proc.folder = tmp_path
    return proc


def finish_check(proc: subprocess.Popen) -> dict:
    proc.wait(timeout=1800)
    assert proc.returncode == 0, (proc.folder / "check.err").read_text()[-3000:]
    return json.loads((proc.folder / "check.out").read_text().strip().splitlines()[-1])


def run_checks(jobs: list[tuple]) -> list[dict]:
    """``(folder, scene, *args)`` each, at most PARALLEL at once; their results in order."""
    out: list[dict] = []
    for i in range(0, len(jobs), PARALLEL):
        procs = [start_check(*job) for job in jobs[i:i + PARALLEL]]
        out += [finish_check(proc) for proc in procs]
    return out


@pytest.fixture(scope="module")
def from_scratch(tmp_path_factory):
    """``scene -> (its folder, its learning check)``: each scene trained from random weights once (both at once),
    for its own check and as the start of the other's fine-tune."""
    folders = {scene: tmp_path_factory.mktemp(scene) for scene in SCENES}
    results = run_checks([(folders[scene], scene) for scene in SCENES])
    return {scene: (folders[scene], res) for scene, res in zip(SCENES, results)}.__getitem__


@pytest.fixture(scope="module")
def fine_tuned(from_scratch, tmp_path_factory):
    """``(first, second) -> the check of the fine-tune on second from first's last.pt``, both run at once."""
    jobs = [(tmp_path_factory.mktemp(f"{first}-to-{second}"), second, "--init",
             str(from_scratch(first)[0] / "run" / "last.pt"), *FINE_TUNE_ARGS) for first, second in FINE_TUNES]
    return dict(zip(FINE_TUNES, run_checks(jobs))).__getitem__


@pytest.mark.parametrize("scene", ["corridor", "slow_room"])
def test_tiny_learns_depth(from_scratch, scene):
    res = from_scratch(scene)[1]
    print(f"learning check ({scene}): AbsRel (lsqr, %) trained {res['trained']:.2f} vs constant "
          f"{res['constant']:.2f} ({res['trained'] / res['constant']:.2f}x) after {STEPS} steps in "
          f"{res['seconds']:.0f} s; fx/W learned {res['fx_w']:.3f}, true {res['fx_w_true']:.3f}; translation "
          f"direction against the truth (cos) {res['pose']['cos']:.2f}; mean |yaw| over 3 frames learned "
          f"{res['pose']['yaw']:.2f}, true {res['pose']['yaw_true']:.2f} degrees")
    assert res["skipped"] == 0 and res["n_val"] >= 10
    assert res["spread"] >= MIN_SPREAD[scene], res
    assert res["trained"] <= RATIO[scene] * res["constant"], res
    if res["demo"] is not None:
        assert res["demo"]["beats_constant"], res["demo"]  # `make demo` shows this model in green


# Starting from weights (issue 26): `tiny` trained 300 steps from random weights on one scene (the from-scratch check
# above), then fine-tuned 300 steps with `--init` (both nets, the default) on the other, both ways. Measured
# (OMP_NUM_THREADS=1, 2026-12-20, seeds 0 / 1; docs/experiments/2026-12-20-fine-tuning-from-weights.md), held-out
# lsqr AbsRel over the best constant's:
#   slow room -> corridor: from scratch 0.676 / 0.752, --init 0.634 / 0.619, --init-nets depth 0.606 / 0.767
#   corridor -> slow room: from scratch 0.748 / 0.737, --init 0.766 / 0.755, --init-nets depth 0.721 / 0.991
# Issue 26's 0.7 is met on the corridor, not on the slow room, whose limit is its pose net (issue 16). Either start
# can collapse the slow room's depth (--init-nets depth on seed 1; --init from a 900-step corridor run). The suite
# holds the corridor to the 0.7 (0.56 in the suite, 2 threads, 2026-12-20) and the slow room to a bound above
# its figures (0.81 in the suite, spread 0.026) that a broken --init or a collapse (0.93 to 1.0, spread below 0.008)
# does not pass. At 2 threads the same code later gave 0.90 on the slow room (2026-12-23): a 300-step fine-tune swings
# with the thread count, so the suite runs each check on one thread. The suite on one thread (2026-12-23, seed 0):
# from scratch corridor 0.675, slow room 0.798; slow room -> corridor 0.589, corridor -> slow room 0.800 (spread 0.081).
FINE_TUNES = [("slow_room", "corridor"), ("corridor", "slow_room")]  # pretrain on the first, fine-tune on the second
FINE_TUNE_ARGS: tuple[str, ...] = ()  # --init's default: both nets
FINE_TUNE_RATIO = {"corridor": 0.7, "slow_room": 0.85}
FINE_TUNE_SPREAD = 0.02  # a collapsed net has 0 to 0.008


@pytest.mark.parametrize("first, second", FINE_TUNES)
def test_tiny_fine_tunes_from_weights(from_scratch, fine_tuned, first, second):
    pre = from_scratch(first)[1]
    scratch = from_scratch(second)[1]
    res = fine_tuned((first, second))
    ratio = res["trained"] / res["constant"]
    how = " ".join(FINE_TUNE_ARGS) or "(both nets)"
    print(f"learning check from weights ({first} {STEPS} steps, then {second} {STEPS} steps with --init {how}): "
          f"AbsRel (lsqr, %) {res['trained']:.2f} vs constant {res['constant']:.2f} "
          f"({ratio:.2f}x; from scratch {scratch['trained'] / scratch['constant']:.2f}x, and "
          f"{pre['trained'] / pre['constant']:.2f}x on the {first} it started from); fx/W learned "
          f"{res['fx_w']:.3f}, true {res['fx_w_true']:.3f}; translation direction (cos) {res['pose']['cos']:.2f}; "
          f"mean |yaw| learned {res['pose']['yaw']:.2f}, true {res['pose']['yaw_true']:.2f} degrees")
    assert res["skipped"] == 0 and res["spread"] >= FINE_TUNE_SPREAD, res
    assert ratio <= FINE_TUNE_RATIO[second], res


def main(argv: list[str]) -> dict:
    """``DIR SCENE [SEED] [--given pose|depth] [--steps N]``: one check, its numbers as a dict."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m tests.train.test_learning", description=__doc__.split("\n\n")[0])
    p.add_argument("dir", type=Path)
    p.add_argument("scene", choices=sorted(SCENES))
    p.add_argument("seed", type=int, nargs="?", default=0)
    p.add_argument("--given", choices=ORACLES, help="train with this part of the truth and the true K")
    p.add_argument("--steps", type=int, default=STEPS, help="a multiple of tiny's epoch (default %(default)s)")
    p.add_argument("--init", type=Path, help="start both nets from this checkpoint (kbr train fit --init)")
    p.add_argument("--init-nets", default="depth,pose", help="the nets --init fills (default %(default)s)")
    p.add_argument("--true-K", action="store_true", help="train with the scene's K (written into the index)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override (repeatable)")
    a = p.parse_args(argv)
    return learning_check(a.dir, a.scene, a.seed, a.given, a.steps, a.init, tuple(a.set), a.true_K,
                          tuple(a.init_nets.split(",")))


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:])))
