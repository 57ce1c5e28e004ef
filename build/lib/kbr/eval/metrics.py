"""Depth metrics on masked pixels and point-cloud metrics on back-projected depth maps.

Units follow the KITTI depth benchmark devkit, as in the KBR tables:

===================  ==============================================  ========
key                  definition (p = prediction, t = target)          unit
===================  ==============================================  ========
``abs_rel``          mean(|p - t| / t)                                 %
``sq_rel``           mean((p - t)^2 / t^2)  (benchmark definition)     %
``sq_rel_eigen``     mean((p - t)^2 / t)    (Eigen's, monodepth2's)    m
``rmse``             sqrt(mean((p - t)^2))                             m
``mae``              mean(|p - t|)                                     m
``log_rmse``         sqrt(mean(e^2)), e = log p - log t                100 log(m)
``log_si``           sqrt(mean(e^2) - mean(e)^2)                       100 log(m)
``inv_rmse``         sqrt(mean((1/p - 1/t)^2))                         1/km
``delta_1.25^k``     share of max(p/t, t/p) < 1.25^k                   %
``precision_10``     share of predicted points within 10 cm of target  %
``recall_10``        share of target points within 10 cm of prediction %
``f_score_{5,10,20}`` 2PR / (P + R) at 5/10/20 cm                      %
``chamfer``          mean NN distance pred->target + target->pred      m
===================  ==============================================  ========

These are the definitions of jspenmar/slowtv_monodepth ``src/core/metrics.py`` (``metrics_eigen`` followed by
``metrics_benchmark``, which overwrites the shared keys, so AbsRel, SqRel and LogRMSE are the benchmark's, in %;
``metrics_pointcloud``). The edge metrics of SYNS-Patches (``edge_acc``, ``edge_comp``, ``dir_*``) are in
``eval.edges``.

The point-cloud metrics follow the protocol (``eval.protocol``). ``kbr``: every second point of each cloud is
queried against the other, full cloud (``_chamfer_dist``: ``pred[::2]``, ``target[::2]``), the distances are
cast to float32, and ``F = 2PR / (P + R + 1e-5)``, 0 when P and R are both below 1e-3 (``_metrics_pts``).
``corrected``: every point, float64 distances, ``F = 2PR / (P + R)``.

How the nearest neighbours are found (the numbers do not depend on it: every distance is exact). Each cloud
gets one KD-tree (scipy's ``cKDTree``, ``compact_nodes=False``: on clouds back-projected from depth maps it
answers queries far off the surface many times faster than scipy's default, with the same distances), and
its query points are taken in that tree's own order, so that consecutive queries are neighbours in space and
walk the same branches of the other tree. With ``chamfer`` every query is exact; without it the search stops at
the largest F-Score threshold (20 cm), beyond which a point is a miss at every threshold. On several threads
(``workers``, -1 = all cores) the two trees are built side by side and the queries of both directions, in
chunks of ``QUERY_CHUNK`` consecutive points in tree order, go to whichever thread is free (scipy releases the
GIL in both): one scipy call per direction would split its queries into equal halves, one of which may hold
most of the costly points far off the other surface, and would build the trees one after the other.

A per-pixel upper bound (``||P_i - T_i||``, both points of a pixel are in both clouds) was tried as
``distance_upper_bound``: the same distances, but no faster on the benchmark's scenes (the first leaf a
tree-ordered query visits already bounds it about as tightly), so there is one exact search.

Cap on the points per cloud (``CLOUD_MAX_POINTS`` = 2**21 = 2,097,152): an image's query stride is
``max(stride, ceil(n_valid / max_points))`` (``cloud_stride``), so at most ``max_points`` points of each cloud are
queried (each query still searches the other cloud in full) and an image within the cap keeps the requested
stride. The cap is set so that every standard benchmark is scored exactly at the default stride: NYUD-v2 and TUM
480x640 (307,200 points), DIODE 768x1024 (786,432), SYNS-Patches 376x1242 (466,992), Sintel 436x1024
(446,464), Mannequin Challenge MVS depth (at most 1600 px on the long side in KBR's COLMAP export), KITTI and
DDAD (sparse LiDAR), and even a dense full-HD 1080x1920 map (2,073,600).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from kbr.eval.geometry import backproject

DEPTH_KEYS = ("abs_rel", "sq_rel", "sq_rel_eigen", "rmse", "log_rmse", "mae", "inv_rmse", "log_si",
              "delta_1.25", "delta_1.25^2", "delta_1.25^3")
CLOUD_THRESHOLDS_M = (0.05, 0.10, 0.20)
CLOUD_KEYS = ("f_score_5", "f_score_10", "f_score_20", "precision_10", "recall_10", "chamfer")
UNITS = {"abs_rel": "%", "sq_rel": "%", "sq_rel_eigen": "m", "rmse": "m", "mae": "m", "log_rmse": "100*log(m)",
         "log_si": "100*log(m)",
         "inv_rmse": "1/km", "delta_1.25": "%", "delta_1.25^2": "%", "delta_1.25^3": "%", "f_score_5": "%",
         "f_score_10": "%", "f_score_20": "%", "precision_10": "%", "recall_10": "%", "chamfer": "m",
         "edge_acc": "px", "edge_comp": "px", "dir_acc": "%", "dir_under": "%", "dir_over": "%"}
HIGHER_IS_BETTER = {"delta_1.25", "delta_1.25^2", "delta_1.25^3", "f_score_5", "f_score_10", "f_score_20",
                    "precision_10", "recall_10", "dir_acc"}


def depth_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Image-based depth metrics over valid pixels.

    Args:
        pred: (N,) aligned predicted depth, all > 0.
        target: (N,) target depth, all > 0.

    Returns:
        A dict with ``DEPTH_KEYS`` (see the module table for units).
    """
    p = np.asarray(pred, dtype=np.float64).ravel()
    t = np.asarray(target, dtype=np.float64).ravel()
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and target {t.shape} differ")
    if p.size == 0:
        raise ValueError("no valid pixels")
    if (p <= 0).any() or (t <= 0).any():
        raise ValueError("depth metrics need strictly positive depths (clip the prediction first)")
    err = p - t
    err_log = np.log(p) - np.log(t)
    err_inv = 1000.0 * (1.0 / p - 1.0 / t)
    ratio = np.maximum(p / t, t / p)
    mean_log_sq = float(np.mean(err_log**2))
    return {
        "abs_rel": 100.0 * float(np.mean(np.abs(err) / t)),
        "sq_rel": 100.0 * float(np.mean(err**2 / t**2)),
        "sq_rel_eigen": float(np.mean(err**2 / t)),  # the SqRel of the KITTI Eigen tables (monodepth2 and before)
        "rmse": float(np.sqrt(np.mean(err**2))),
        "log_rmse": 100.0 * float(np.sqrt(mean_log_sq)),
        "mae": float(np.mean(np.abs(err))),
        "inv_rmse": float(np.sqrt(np.mean(err_inv**2))),
        "log_si": 100.0 * float(np.sqrt(max(mean_log_sq - float(np.mean(err_log)) ** 2, 0.0))),
        "delta_1.25": 100.0 * float(np.mean(ratio < 1.25)),
        "delta_1.25^2": 100.0 * float(np.mean(ratio < 1.25**2)),
        "delta_1.25^3": 100.0 * float(np.mean(ratio < 1.25**3)),
    }


CLOUD_BOUND_M = max(CLOUD_THRESHOLDS_M)  # farther than this, a point is a miss at every F-Score threshold
CLOUD_MAX_POINTS = 2**21  # points queried per cloud at most (see the module docstring)


def cloud_stride(n_points: int, stride: int = 1, max_points: int | None = CLOUD_MAX_POINTS) -> int:
    """The query stride the point-cloud metrics use on a cloud of ``n_points`` points.

    Args:
        n_points: valid pixels of the image (both clouds hold that many points).
        stride: the requested stride (1 = every point).
        max_points: the cap on the queried points per cloud; None = no cap.

    Returns:
        ``max(stride, ceil(n_points / max_points))``: at most ``max_points`` points are queried.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if max_points is None:
        return stride
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1 (or None for no cap), got {max_points}")
    return max(stride, -(-int(n_points) // int(max_points)))


TREE_LEAFSIZE = 64  # cKDTree leaf size: on depth-map clouds, faster to build and to query than scipy's 16


def _tree(dst: np.ndarray):
    """A KD-tree on ``dst`` (``compact_nodes=False``, see the module docstring)."""
    from scipy.spatial import cKDTree

    if len(dst) == 0:
        raise ValueError("empty reference cloud")
    return cKDTree(dst, compact_nodes=False, leafsize=TREE_LEAFSIZE)


def nn_distances(src: np.ndarray, dst: np.ndarray, workers: int = -1, upper_bound: float = np.inf) -> np.ndarray:
    """Distance from every ``src`` point to its nearest neighbour in ``dst`` (scipy's cKDTree).

    Args:
        src: (N, 3) query points.
        dst: (M, 3) reference points, M >= 1.
        workers: query threads (-1: all cores).
        upper_bound: search no farther than this; a point with no neighbour within it gets ``inf``.

    Returns:
        (N,) float64 Euclidean distances: exact for every point whose nearest neighbour lies within
        ``upper_bound``, ``inf`` for the others.
    """
    dist, _ = _tree(dst).query(src, k=1, workers=workers, distance_upper_bound=upper_bound)
    return dist


QUERY_CHUNK = 8192  # queries per task when the search runs on several threads (see the module docstring)


def search_threads(workers: int) -> int:
    """The threads ``cloud_distances`` uses for ``workers`` (scipy's convention: -1 = all cores).

    Args:
        workers: -1 or a positive count.

    Returns:
        ``os.cpu_count()`` for -1, else ``workers``.
    """
    if workers == -1:
        return os.cpu_count() or 1
    if workers < 1:
        raise ValueError(f"workers must be -1 (all cores) or >= 1, got {workers}")
    return int(workers)


def _query(other, pts: np.ndarray, idx: np.ndarray, bound: float) -> np.ndarray:
    """Distances of ``pts[idx]`` to the tree ``other``, no farther than ``bound`` (one thread)."""
    return other.query(pts[idx], k=1, workers=1, distance_upper_bound=bound)[0]


def cloud_distances(pts_pred: np.ndarray, pts_target: np.ndarray, stride: int = 1, workers: int = -1,
                    exact: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour distances both ways between two clouds, querying every ``stride``-th point.

    Args:
        pts_pred: (N, 3) predicted points.
        pts_target: (M, 3) target points.
        stride: query ``pts[::stride]`` of each cloud (against the full other cloud).
        workers: threads (-1: all cores): the two trees are built side by side and the queries of both
            directions are shared out in chunks of ``QUERY_CHUNK`` (the same distances on any count).
        exact: the exact distance of every query; False stops at 20 cm (farther points get ``inf``).

    Returns:
        (pred_nn, target_nn): float64 distances of ``pts_pred[::stride]`` to the target cloud and of
        ``pts_target[::stride]`` to the predicted cloud, in that order.
    """
    threads = search_threads(workers)
    bound = np.inf if exact else CLOUD_BOUND_M * (1 + 1e-9)  # a hair above: no rounding drops a point inside
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    try:
        # scipy builds and queries without the GIL: with threads the two builds, then the chunks, run side by side
        trees = tuple(pool.map(_tree, (pts_pred, pts_target)) if pool else map(_tree, (pts_pred, pts_target)))
        out, tasks = [], []
        for pts, own, other in ((pts_pred, trees[0], trees[1]), (pts_target, trees[1], trees[0])):
            order = own.indices  # the query points in their tree's order: neighbours in space follow each other
            if stride > 1:
                order = order[order % stride == 0]
            dist = np.empty(-(-len(pts) // stride))
            out.append(dist)
            step = QUERY_CHUNK if pool else len(order)
            chunks = [order[lo:lo + step] for lo in range(0, len(order), step)]
            tasks += [(other, pts, idx, dist) for idx in chunks]

        def run(task):
            other, pts, idx, dist = task
            dist[idx // stride] = _query(other, pts, idx, bound)

        for _ in (pool.map(run, tasks) if pool else map(run, tasks)):
            pass
    finally:
        if pool is not None:
            pool.shutdown()
    return out[0], out[1]


def precision_recall_f(pred_nn: np.ndarray, target_nn: np.ndarray, th: float,
                       protocol: str = "corrected") -> tuple[float, float, float]:
    """Precision, recall and F-score (all in %) at a distance threshold.

    Args:
        pred_nn: (N,) distance from each predicted point to the target cloud.
        target_nn: (M,) distance from each target point to the predicted cloud.
        th: threshold in metres; a point is correct when its distance is ``< th``.
        protocol: ``corrected``: ``F = 2PR / (P + R)``, 0 when P + R == 0. ``kbr``: the authors' ``_metrics_pts``,
            ``F = 2PR / (P + R + 1e-5)`` and 0 when P and R are both below 1e-3; pass float32 distances, which
            are compared with the threshold in float32 as there.

    Returns:
        (precision, recall, f_score), each in [0, 100].
    """
    if protocol == "kbr":
        th = np.float32(th) if pred_nn.dtype == np.float32 else th
        p, r = float(np.mean(pred_nn < th)), float(np.mean(target_nn < th))
        f = 0.0 if (p < 1e-3 and r < 1e-3) else 2 * p * r / (p + r + 1e-5)
        return 100.0 * p, 100.0 * r, 100.0 * f
    p = float(np.mean(pred_nn < th))
    r = float(np.mean(target_nn < th))
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return 100.0 * p, 100.0 * r, 100.0 * f


def pointcloud_metrics(pred: np.ndarray, target: np.ndarray, mask: np.ndarray, K: np.ndarray,
                       stride: int = 1, workers: int = -1, chamfer: bool = True,
                       protocol: str = "corrected") -> dict[str, float]:
    """Point-cloud metrics (Ornek et al. 2022) from back-projecting prediction and target with ``K``.

    Both clouds hold the same pixels (``mask``); each is searched with a KD-tree built on the other. The
    caller picks the stride (the protocol's, raised by the point cap: ``cloud_stride``); this function queries
    every ``stride``-th point.

    Args:
        pred: (H, W) aligned predicted depth.
        target: (H, W) target depth.
        mask: (H, W) bool valid pixels.
        K: (4, 4) intrinsics of the target resolution.
        stride: query every ``stride``-th point only (``kbr``: 2, as the authors; 1 = every point).
        workers: KD-tree query threads (-1: all cores).
        chamfer: also compute ``chamfer``, which needs the exact distance of the points beyond the largest
            threshold; without it those points cost next to nothing and the key is left out.
        protocol: ``kbr`` (float32 distances, the authors' F-Score) or ``corrected`` (see the module docstring).

    Returns:
        A dict with ``CLOUD_KEYS`` (without ``chamfer`` when ``chamfer`` is False).
    """
    if pred.shape != target.shape or mask.shape != target.shape:
        raise ValueError(f"shapes differ: pred {pred.shape}, target {target.shape}, mask {mask.shape}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    pts_pred = backproject(pred, K, mask)
    pts_target = backproject(target, K, mask)
    if len(pts_pred) == 0:
        raise ValueError("no valid pixels")
    pred_nn, target_nn = cloud_distances(pts_pred, pts_target, stride, workers, exact=chamfer)
    if protocol == "kbr":  # the authors keep float32 distances (`.astype(np.float32)` in `_chamfer_dist`)
        pred_nn, target_nn = pred_nn.astype(np.float32), target_nn.astype(np.float32)
    out = {}
    for th in CLOUD_THRESHOLDS_M:
        p, r, f = precision_recall_f(pred_nn, target_nn, th, protocol)
        cm = round(th * 100)
        out[f"f_score_{cm}"] = f
        if cm == 10:
            out["precision_10"], out["recall_10"] = p, r
    if chamfer:
        out["chamfer"] = float(pred_nn.mean() + target_nn.mean())
    return {k: out[k] for k in CLOUD_KEYS if k in out}
