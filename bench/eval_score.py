"""Time ``eval.score`` on synthetic 384x640 images with exact depth, point-cloud metrics included.

Run: ``.venv/bin/python bench/eval_score.py [--n 100] [--n-exact 10] [--jobs 1 [2 ...]]``. Variants, measured side
by side in one run on the same predictions (a smooth 15% disparity error field, half resolution, lsqr):

- image metrics only (``--no-cloud``), LiDAR-like sparse targets (5% of the pixels valid, as KITTI/DDAD), and
  dense targets with every 8th point queried, on ``--n`` images;
- dense point clouds, before and after, on the first ``--n-exact`` images (default 10: the original search takes
  about 2.5 s an image on a 2-core machine; each line gives the per-100-images figure it implies). The variants
  take turns image by image, so that a load on a shared machine weighs on all alike:

  * before: the original implementation (commit c3de957, ``nn_distances``): every point of each cloud, one
    scipy ``cKDTree(dst)`` with scipy's defaults per direction and one plain exact query
    ``query(src, workers=-1)``, in pixel order; the float64 distances and ``F = 2PR / (P + R)`` of
    ``--protocol corrected``;
  * after, ``--protocol kbr``: what the published numbers need, the authors' every-second point, with the search
    ``kbr eval score`` runs (one KD-tree per cloud, ``compact_nodes=False``, leaf size ``TREE_LEAFSIZE``, each
    cloud's queries in its own tree's order, one exact pass; with all cores the two trees built side by side and
    the queries shared out in chunks of ``QUERY_CHUNK``);
  * after, ``--protocol kbr``, one call: the same search without the thread pool (the trees built one after the
    other, one scipy ``query(..., workers=-1)`` per direction), as it was before this thread pool;
  * after, ``--protocol corrected``: every point, the search ``kbr eval score`` runs;
  * the authors' search (when scikit-learn is installed): slowtv_monodepth ``src/core/metrics.py``
    ``_chamfer_dist``, sklearn's ``NearestNeighbors(algorithm='kd_tree', n_jobs=1)`` fitted on each cloud in turn
    and queried with every second point of the other, in pixel order, one thread; beside it our ``kbr`` search on
    one thread (``cloud_workers=1``), so that the ratio is search against search, not cores against one core;
  * checks, image by image and bit for bit: ``kbr`` scored with the original search at the authors' stride gives
    the same metrics as the three ``kbr`` searches, and ``corrected`` gives the before variant's;
  * with a second ``--jobs`` value (e.g. ``--jobs 1 2``), before and after ``kbr`` again with that many worker
    processes (``kbr eval score --jobs``), each image on one core, each variant on all the images in one call;

- a poor prediction (a constant disparity, a degenerate fit: most points lie beyond the largest F-Score
  threshold), ``kbr``, with and without the chamfer distance.

The speed-up lines are ratios of the before and after times measured in this run. ``--jobs`` is ``kbr eval
score --jobs`` (worker processes, one KD-tree thread each); ``kbr eval suite`` and ``make eval`` score with one
process and all cores' threads.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import kbr.eval.metrics as metrics_module
from kbr.eval.demo import noisy_prediction
from kbr.eval.score import ScoreConfig, score
from kbr.eval.synth.planes import render_scene
from kbr.eval.targets import Targets

SEARCH = metrics_module.cloud_distances  # what ``kbr eval score`` runs


def original_search(pts_pred, pts_target, stride=1, workers=-1, exact=True):
    """The original implementation's search (c3de957 ``eval/metrics.py``, ``nn_distances``): per direction
    ``cKDTree(dst)`` with scipy's defaults and one plain exact query of ``src[::stride]`` in pixel order."""
    from scipy.spatial import cKDTree

    if not exact:
        raise ValueError("the original search is exact only")
    return tuple(cKDTree(dst).query(src[::stride], k=1, workers=workers)[0]
                 for src, dst in ((pts_pred, pts_target), (pts_target, pts_pred)))


def one_call_search(pts_pred, pts_target, stride=1, workers=-1, exact=True):
    """The tree-order search without the thread pool: the trees built in turn, one scipy call per direction."""
    bound = np.inf if exact else metrics_module.CLOUD_BOUND_M * (1 + 1e-9)
    trees = metrics_module._tree(pts_pred), metrics_module._tree(pts_target)
    out = []
    for pts, own, other in ((pts_pred, trees[0], trees[1]), (pts_target, trees[1], trees[0])):
        order = own.indices[own.indices % stride == 0] if stride > 1 else own.indices
        dist = np.empty(-(-len(pts) // stride))
        dist[order // stride] = other.query(pts[order], k=1, workers=workers, distance_upper_bound=bound)[0]
        out.append(dist)
    return out[0], out[1]


def authors_search(pts_pred, pts_target, stride=1, workers=-1, exact=True):
    """The authors' search (slowtv_monodepth ``src/core/metrics.py`` ``_chamfer_dist``): sklearn's KD-tree on one
    thread, fitted on the target cloud then on the predicted one, queried with ``src[::stride]`` in pixel order."""
    import sklearn.neighbors as skln

    if not exact:
        raise ValueError("the authors' search is exact only")
    out = []
    for src, dst in ((pts_pred, pts_target), (pts_target, pts_pred)):
        nn = skln.NearestNeighbors(n_neighbors=1, algorithm="kd_tree", n_jobs=1, metric="euclidean").fit(dst)
        out.append(nn.kneighbors(src[::stride], return_distance=True)[0][:, 0])
    return out[0], out[1]


def timed(pred, targets, cfg, jobs, search=None):
    """(seconds, result) of ``score``; ``search`` swaps the nearest-neighbour search."""
    metrics_module.cloud_distances = SEARCH if search is None else search
    try:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = score(pred, targets, cfg, jobs=jobs)
        return time.perf_counter() - t0, result
    finally:
        metrics_module.cloud_distances = SEARCH


def side_by_side(pred, depth, K, variants, jobs):
    """Score ``variants`` ({name: (cfg, search)}) taking turns image by image (all the images at once if jobs > 1).

    Returns:
        {name: (seconds, per-image results, mean metrics)}.
    """
    secs = dict.fromkeys(variants, 0.0)
    per = {name: [] for name in variants}
    step = 1 if jobs <= 1 else len(pred)  # with worker processes, one pool per variant for all the images
    for lo in range(0, len(pred), step):
        targets = Targets(depth[lo:lo + step], K[lo:lo + step])
        for name, (cfg, search) in variants.items():
            dt, r = timed(pred[lo:lo + step], targets, cfg, jobs, search)
            secs[name] += dt
            per[name] += [{**item, "index": lo + item["index"]} for item in r["per_image"]]
    out = {}
    for name, items in per.items():
        keys = [k for k in items[0] if isinstance(items[0][k], float) and k not in ("scale", "shift")]
        out[name] = secs[name], items, {k: float(np.mean([it[k] for it in items])) for k in keys}
    return out


def line(name, dt, n, m):
    f = f", f_score_10 {m['f_score_10']:.4f}" if "f_score_10" in m else ""
    f += f", chamfer {m['chamfer']:.4f}" if "chamfer" in m else ""
    per = f" = {dt * 100 / n:6.1f} s per 100" if n != 100 else ""
    print(f"  {name:58s} {dt:7.2f} s{per}  (abs_rel {m['abs_rel']:.3f}{f})", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--jobs", type=int, nargs="+", default=[1], help="worker processes; more than one value: the "
                    "dense before/after again with each further value")
    ap.add_argument("--n-exact", type=int, default=10, help="images for the dense before/after variants")
    args = ap.parse_args()
    import multiprocessing

    import scipy

    jobs = args.jobs[0]
    hw = (384, 640)
    _, depth, K = render_scene(args.n, hw, seed=0)
    pred = noisy_prediction(depth, seed=0)[:, ::2, ::2].copy()  # half resolution, as a network would output
    sparse = depth * (np.random.default_rng(0).random(depth.shape) < 0.05)
    k = min(args.n_exact, args.n)
    dense_k = Targets(depth[:k], K[:k])
    print(f"eval.score on {args.n} images of {hw[0]}x{hw[1]} (pred {pred.shape[1]}x{pred.shape[2]}, lsqr, "
          f"jobs {jobs}, {os.cpu_count()} cores, scipy {scipy.__version__})")
    for name, targets, cfg in (
            ("image metrics only (--no-cloud)", Targets(depth, K), ScoreConfig(max_depth=80.0, cloud=False)),
            ("sparse 5%, point clouds, kbr", Targets(sparse, K), ScoreConfig(max_depth=80.0)),
            ("dense, point clouds --cloud-stride 8", Targets(depth, K), ScoreConfig(max_depth=80.0, cloud_stride=8))):
        dt, r = timed(pred, targets, cfg, jobs)
        line(name, dt, len(targets), r["metrics"])

    corrected = ScoreConfig(max_depth=80.0, protocol="corrected")
    kbr = ScoreConfig(max_depth=80.0, protocol="kbr")
    names = {"before": f"before: original search, every point [{k} images]",
             "kbr": f"after: --protocol kbr (every 2nd point) [{k} images]",
             "one_call": f"after: --protocol kbr, one call per direction [{k} images]",
             "corrected": f"after: --protocol corrected (every point) [{k} images]",
             "kbr_original": f"check: --protocol kbr, original search [{k} images]"}
    res = side_by_side(pred[:k], depth[:k], K[:k], {
        "before": (corrected, original_search), "kbr": (kbr, None), "one_call": (kbr, one_call_search),
        "corrected": (corrected, None), "kbr_original": (kbr, original_search)}, jobs)
    for key, name in names.items():
        line(name, res[key][0], k, res[key][2])
    try:
        import sklearn
    except ImportError:
        print("  the authors' search (sklearn KD-tree): skipped, scikit-learn is not installed "
              "(pip install scikit-learn)")
    else:
        one = ScoreConfig(max_depth=80.0, protocol="kbr", cloud_workers=1)
        auth = side_by_side(pred[:k], depth[:k], K[:k], {"authors": (one, authors_search), "ours": (one, None)}, 1)
        line(f"authors' search: sklearn {sklearn.__version__} KD-tree, 1 thread [{k} images]", auth["authors"][0], k,
             auth["authors"][2])
        line(f"after: --protocol kbr, 1 thread [{k} images]", auth["ours"][0], k, auth["ours"][2])
        diff = max(abs(a["f_score_10"] - b["f_score_10"]) for a, b in zip(auth["authors"][1], auth["ours"][1]))
        print(f"  speed-up, the authors' search / ours (1 thread each, --protocol kbr): "
              f"{auth['authors'][0] / auth['ours'][0]:.2f}x; per image {auth['authors'][0] / k:.2f} s against "
              f"{auth['ours'][0] / k:.2f} s; largest f_score_10 difference {diff:.2g}", flush=True)
    same_kbr = res["kbr"][1] == res["kbr_original"][1] == res["one_call"][1]
    same_corrected = res["corrected"][1] == res["before"][1]
    dt = {key: v[0] for key, v in res.items()}
    print(f"  speed-up, before / after kbr: {dt['before'] / dt['kbr']:.2f}x; before / after corrected: "
          f"{dt['before'] / dt['corrected']:.2f}x; before / kbr one call: {dt['before'] / dt['one_call']:.2f}x")
    print(f"  time / after kbr: one call per direction {dt['one_call'] / dt['kbr']:.2f}x (leaf size "
          f"{metrics_module.TREE_LEAFSIZE}, query chunk {metrics_module.QUERY_CHUNK})")
    print(f"  per-image metrics identical to the original search's, bit for bit: kbr (all three searches) "
          f"{same_kbr}, corrected {same_corrected}", flush=True)
    for more in args.jobs[1:]:
        if more > 1 and multiprocessing.get_start_method() != "fork":
            print(f"  --jobs {more}: skipped, the worker processes would not see the swapped search (start method "
                  f"{multiprocessing.get_start_method()})")
            continue
        res_j = side_by_side(pred[:k], depth[:k], K[:k], {"before": (corrected, original_search),
                                                          "kbr": (kbr, None)}, more)
        line(f"before, --jobs {more} [{k} images]", res_j["before"][0], k, res_j["before"][2])
        line(f"after: --protocol kbr, --jobs {more} [{k} images]", res_j["kbr"][0], k, res_j["kbr"][2])
        same = res_j["kbr"][1] == res["kbr"][1] and res_j["before"][1] == res["before"][1]
        print(f"  speed-up with --jobs {more}, before / after kbr: {res_j['before'][0] / res_j['kbr'][0]:.2f}x; "
              f"after kbr, --jobs {jobs} / --jobs {more}: {res['kbr'][0] / res_j['kbr'][0]:.2f}x; metrics identical "
              f"to --jobs {jobs}'s: {same}", flush=True)

    poor = np.full_like(pred[:k], 0.3)  # constant: a degenerate fit
    dt, r = timed(poor, dense_k, kbr, jobs)
    line(f"poor pred, kbr [{k} images]", dt, k, r["metrics"])
    dt, r = timed(poor, dense_k, ScoreConfig(max_depth=80.0, chamfer=False), jobs)
    line(f"poor pred, kbr --no-chamfer [{k} images]", dt, k, r["metrics"])


if __name__ == "__main__":
    main()
