"""Scoring predictions against targets: resize -> mask -> align -> clip -> metrics, averaged over images.

The pipeline is that of jspenmar/slowtv_monodepth ``src/core/evaluator.py`` (``MonoDepthEvaluator.__call__`` and
``run``): the scaled disparity is resized bilinearly to the target (their ``cv2.resize`` INTER_LINEAR, which never
antialiases: ``resize_to``), pixels with target depth in (min_depth, max_depth), inside the crop and with a positive
prediction are kept, the prediction is aligned (``eval.align``), clipped to [min_depth, max_depth], and each
image's metrics are averaged over the images that have valid pixels. With depth-boundary masks (SYNS-Patches) a
second pass scores the edge pixels: the ``*_edges`` metrics and ``eval.edges`` (EdgeAcc, EdgeComp, DirAcc, ...).
``ScoreConfig.protocol`` picks ``kbr`` (the published pipeline, quirks included) or ``corrected`` (see
``eval.protocol``).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from kbr.eval.align import DegenerateAlignment, align, nearly_constant, parse_align
from kbr.eval.edges import edge_metrics
from kbr.eval.geometry import crop_mask, resize_linear
from kbr.eval.metrics import CLOUD_MAX_POINTS, UNITS, cloud_stride, depth_metrics, pointcloud_metrics
from kbr.eval.protocol import DEFAULT_PROTOCOL, check_protocol
from kbr.eval.targets import Targets

FALLBACKS = ("zero", "median")
PROTOCOL_CLOUD_STRIDE = {"kbr": 2, "corrected": 1}  # kbr: the authors query every second point


class EvalWarning(UserWarning):
    """Images skipped (no valid pixels) or alignment fits that were degenerate."""


class NothingScored(ValueError):
    """No image had a valid pixel: there is no mean to report (``kbr eval score`` exits 2)."""


@dataclass(frozen=True)
class ScoreConfig:
    """How to score.

    Attributes:
        align: ``lsqr``, ``median``, ``none`` or a fixed scale (see ``eval.align``).
        min_depth: targets and aligned predictions below this are invalid / clipped (m).
        max_depth: targets at or above this are invalid, predictions are clipped to it (m); None = no limit.
        crop: ``eigen``, ``nyud`` or ``none`` (applied as named; the dataset defaults are in ``eval.targets``).
        cloud: compute the point-cloud metrics (needs a real K).
        cloud_stride: query every n-th point in the point-cloud metrics; None = the protocol's (``kbr``: 2, as
            the authors; ``corrected``: 1, every point). Resolved on construction.
        fallback: what a degenerate fit becomes: ``zero`` (scale = shift = 0, the prediction collapses to
            min_depth, as the authors' evaluator scores it) or ``median`` (median scaling). The image is flagged
            ``degenerate`` in the result either way.
        cloud_workers: threads of the point-cloud search, tree builds and queries (-1: all cores).
        cloud_max_points: cap on the points queried per cloud: an image with more valid pixels is queried with
            stride ``max(cloud_stride, ceil(n_valid / cloud_max_points))`` (``eval.metrics.cloud_stride``);
            None = no cap. The default leaves every standard benchmark exact.
        chamfer: compute the chamfer distance (exact; it needs the far points' distances, the F-Scores do not).
        protocol: ``kbr`` or ``corrected`` (``eval.protocol``).
    """

    align: str | float = "lsqr"
    min_depth: float = 1e-3
    max_depth: float | None = None
    crop: str = "none"
    cloud: bool = True
    cloud_stride: int | None = None
    fallback: str = "zero"
    cloud_workers: int = -1
    cloud_max_points: int | None = CLOUD_MAX_POINTS
    chamfer: bool = True
    protocol: str = DEFAULT_PROTOCOL

    def __post_init__(self):
        check_protocol(self.protocol)
        if self.cloud_stride is None:
            object.__setattr__(self, "cloud_stride", PROTOCOL_CLOUD_STRIDE[self.protocol])
        if self.fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {', '.join(FALLBACKS)}, got {self.fallback!r}")
        parse_align(self.align)
        if self.min_depth <= 0:
            raise ValueError(f"min_depth must be > 0, got {self.min_depth}")
        if self.max_depth is not None and self.max_depth <= self.min_depth:
            raise ValueError(f"max_depth {self.max_depth} must exceed min_depth {self.min_depth}")
        crop_mask(self.crop, 4, 4)  # validates the name
        if self.cloud_stride < 1:
            raise ValueError(f"cloud_stride must be >= 1, got {self.cloud_stride}")
        if self.cloud_max_points is not None and self.cloud_max_points < 1:
            raise ValueError(f"cloud_max_points must be >= 1 (or None for no cap), got {self.cloud_max_points}")


@dataclass
class ItemScore:
    """The outcome for one image: ``status`` is ``ok``, ``degenerate`` (see ``ScoreConfig.fallback``) or ``empty``.

    ``cloud_stride`` is the stride the point-cloud metrics used on this image (None without them);
    ``edge_scale``/``edge_shift`` the alignment of the edge pass (None without edges).
    """

    index: int
    status: str
    metrics: dict[str, float] = field(default_factory=dict)
    scale: float | None = None
    shift: float | None = None
    n_pixels: int = 0
    reason: str = ""
    cloud_stride: int | None = None
    edge_scale: float | None = None
    edge_shift: float | None = None


def resize_to(pred: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a (h, w) prediction to the target's (H, W) as the authors' evaluator does, enlarging or shrinking.

    slowtv_monodepth ``src/core/evaluator.py`` ``upsample`` calls ``cv2.resize(pred, (w, h), INTER_LINEAR)``, which
    never antialiases; ``eval.geometry.resize_linear`` is that arithmetic (PIL's bilinear filter, used before,
    widens when it shrinks and smooths a larger prediction than the ground truth).

    Args:
        pred: (h, w) float map.
        hw: target (H, W).

    Returns:
        (H, W) float32.
    """
    return resize_linear(pred, hw)


def valid_mask(depth: np.ndarray, cfg: ScoreConfig) -> np.ndarray:
    """(H, W) bool: target depth inside (min_depth, max_depth) and inside the crop."""
    mask = depth > cfg.min_depth
    if cfg.max_depth is not None:
        mask &= depth < cfg.max_depth
    crop = crop_mask(cfg.crop, *depth.shape)
    if crop is not None:
        mask &= crop
    return mask


def _aligned(pred: np.ndarray, depth: np.ndarray, mask: np.ndarray, cfg: ScoreConfig) -> tuple[
        np.ndarray, float, float, str]:
    """Aligned, clipped depth, scale, shift and the reason the fit is degenerate ("" when it is not)."""
    reason = ""
    try:
        aligned, scale, shift = align(pred, depth, mask, cfg.align, cfg.protocol)
        if scale < 0:  # kbr only: the authors apply an anti-correlated fit as it is
            reason = f"{cfg.align}: fitted scale {scale:.3g} < 0 (anti-correlated), applied as fitted (kbr)"
        elif cfg.protocol == "kbr" and cfg.align == "lsqr" and nearly_constant(pred[mask]):
            reason = (f"lsqr: the prediction is constant over the valid pixels, an ill-conditioned fit (scale "
                      f"{scale:.3g}) applied as fitted (kbr)")
    except DegenerateAlignment as e:
        if cfg.fallback == "median":
            reason = f"{cfg.align}: {e}; aligned with median scaling (--fallback median)"
            try:
                aligned, scale, shift = align(pred, depth, mask, "median", cfg.protocol)
            except DegenerateAlignment as e2:
                raise DegenerateAlignment(f"{reason}, which failed too: {e2}") from None
        else:
            reason = f"{cfg.align}: {e}; scale = shift = 0 as the authors' evaluator (prediction at min_depth)"
            aligned, scale, shift = np.zeros_like(pred, dtype=np.float32), 0.0, 0.0
    hi = np.inf if cfg.max_depth is None else cfg.max_depth
    return np.clip(aligned, cfg.min_depth, hi), scale, shift, reason


def aligned_prediction(pred: np.ndarray, depth: np.ndarray, cfg: ScoreConfig) -> tuple[np.ndarray, np.ndarray]:
    """The prediction as scoring sees it: resized to the target, aligned and clipped, with the pixels it is scored on.

    Args:
        pred: (h, w) scaled disparity.
        depth: (H, W) target depth in metres, 0 = invalid.
        cfg: the protocol (alignment, depth range, crop).

    Returns:
        (aligned depth (H, W) float32, mask (H, W) bool); the mask is empty when no pixel is valid.

    Raises:
        DegenerateAlignment: the fit is ill-posed and ``cfg.fallback`` cannot align it either.
    """
    pred = resize_to(pred, depth.shape)
    pred = np.where(np.isfinite(pred), pred, 0).astype(np.float32)
    mask = valid_mask(depth, cfg) & (pred > 0)
    if not mask.any():
        return np.zeros_like(pred), mask
    return _aligned(pred, depth, mask, cfg)[0], mask


def _cloud(aligned, depth, mask, K, cfg: ScoreConfig, index: int) -> tuple[dict[str, float], int]:
    if K is None:
        raise ValueError(f"item {index}: point-cloud metrics need K")
    stride = cloud_stride(int(mask.sum()), cfg.cloud_stride, cfg.cloud_max_points)
    return pointcloud_metrics(aligned, depth, mask, K, stride=stride, workers=cfg.cloud_workers, chamfer=cfg.chamfer,
                              protocol=cfg.protocol), stride


def score_item(pred: np.ndarray, depth: np.ndarray, K: np.ndarray | None, cfg: ScoreConfig,
               edge: np.ndarray | None = None, index: int = 0) -> ItemScore:
    """Score one prediction.

    Args:
        pred: (h, w) scaled disparity (any resolution; resized to the target).
        depth: (H, W) target depth in metres, 0 = invalid.
        K: (4, 4) intrinsics at (H, W); needed when ``cfg.cloud``.
        cfg: the protocol.
        edge: optional (H, W) bool depth-boundary mask: adds the ``<metric>_edges`` metrics (depth and point
            cloud, on the valid edge pixels) and ``eval.edges.EDGE_KEYS``. Under ``kbr`` they use an alignment
            refitted on the edge pixels, as the authors' second evaluator pass; under ``corrected`` the image's.
        index: the item's index, recorded in the result.

    Returns:
        An ``ItemScore``; ``status == "empty"`` when no pixel is valid (no metrics).
    """
    if pred.ndim != 2 or depth.ndim != 2:
        raise ValueError(f"item {index}: pred and depth must be 2-D, got {pred.shape} and {depth.shape}")
    pred = resize_to(pred, depth.shape)
    finite = np.isfinite(pred)
    pred = np.where(finite, pred, 0).astype(np.float32)
    mask = valid_mask(depth, cfg) & (pred > 0)
    n = int(mask.sum())
    if n == 0:
        return ItemScore(index, "empty", reason="no valid pixels (target outside range/crop or pred <= 0)")
    try:
        aligned, scale, shift, reason = _aligned(pred, depth, mask, cfg)
    except DegenerateAlignment as e:
        return ItemScore(index, "empty", n_pixels=n, reason=str(e))
    status = "degenerate" if reason else "ok"
    metrics = depth_metrics(aligned[mask], depth[mask])
    stride = None
    if cfg.cloud:
        cloud, stride = _cloud(aligned, depth, mask, K, cfg, index)
        metrics |= cloud
    item = ItemScore(index, status, metrics, scale, shift, n, reason, stride)
    if edge is not None:
        emask = mask & edge.astype(bool)
        if emask.any():
            e_aligned, e_scale, e_shift = aligned, scale, shift
            if cfg.protocol == "kbr":
                try:
                    e_aligned, e_scale, e_shift, e_reason = _aligned(pred, depth, emask, cfg)
                except DegenerateAlignment as e:
                    e_aligned, e_reason = None, str(e)
                if e_reason:
                    item.reason = "; ".join(r for r in (item.reason, f"edge pixels: {e_reason}") if r)
            if e_aligned is not None:
                edge_m = depth_metrics(e_aligned[emask], depth[emask])
                if cfg.cloud:
                    edge_m |= _cloud(e_aligned, depth, emask, K, cfg, index)[0]
                metrics |= {f"{k}_edges": v for k, v in edge_m.items()}
                metrics |= edge_metrics(e_aligned, depth, emask, valid=None if cfg.protocol == "kbr" else mask)
                item.edge_scale, item.edge_shift = e_scale, e_shift
    return item


def _score_args(args) -> ItemScore:
    pred, depth, K, cfg, edge, index = args
    return score_item(pred, depth, K, cfg, edge, index)


def score(preds: np.ndarray, targets: Targets, cfg: ScoreConfig, progress=None, jobs: int = 1) -> dict:
    """Score all predictions; the mean of each metric over the scored images.

    Args:
        preds: (N, h, w) scaled disparity, in the order of ``targets``, or a list of N (h_i, w_i) maps.
        targets: the loaded targets.
        cfg: the protocol.
        progress: optional callable ``progress(i)`` after each image (``i``: its index), in order.
        jobs: worker processes (images are independent; the point-cloud metrics dominate the time).

    Returns:
        A JSON-ready dict: ``metrics`` (means), ``std`` (over images), ``n_images``, ``n_scored``,
        ``skipped`` and ``degenerate`` (lists of ``{index, reason}``), ``cloud_stride_used`` (the largest
        point-cloud stride any image used: ``config.cloud_stride`` unless the point cap raised it; None without
        point-cloud metrics), ``config``, ``units``, ``per_image`` (each with its ``cloud_stride``), ``seconds``.

    Raises:
        NothingScored: no image has a valid pixel (e.g. all-NaN predictions).

    Warns:
        EvalWarning: when images are skipped for lack of valid pixels, a fit was degenerate, or the point cap
        raised the point-cloud stride of some images.
    """
    if isinstance(preds, (list, tuple)):  # maps of different sizes (eval.predict.load_preds)
        preds = [np.asarray(p) for p in preds]
        if any(p.ndim != 2 for p in preds):
            raise ValueError("pred maps must be (h, w)")
    else:
        preds = np.asarray(preds)
        if preds.ndim != 3:
            raise ValueError(f"pred must be (N, h, w), got {preds.shape}")
    if len(preds) != len(targets):
        raise ValueError(f"{len(preds)} predictions for {len(targets)} targets")
    if cfg.cloud and targets.K is None:
        raise ValueError("point-cloud metrics need K in the targets")
    t0 = time.perf_counter()
    if jobs > 1:
        cfg = replace(cfg, cloud_workers=1)  # one KD-tree thread per process

    def _args():
        for i in range(len(preds)):
            depth, K, edge = targets.item(i)
            yield preds[i], depth, K, cfg, edge, i

    args = _args()
    items = []
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs) as pool:
            for item in pool.map(_score_args, args, chunksize=4):
                items.append(item)
                if progress is not None:
                    progress(item.index)
    else:
        for a in args:
            items.append(_score_args(a))
            if progress is not None:
                progress(a[-1])
    skipped = [{"index": it.index, "reason": it.reason} for it in items if it.status == "empty"]
    degenerate = [{"index": it.index, "reason": it.reason} for it in items if it.status == "degenerate"]
    if skipped:
        warnings.warn(f"{len(skipped)} of {len(items)} images skipped (no valid pixels): "
                      f"{[s['index'] for s in skipped][:20]}", EvalWarning, stacklevel=2)
    if degenerate:
        how = ("aligned with median scaling" if cfg.fallback == "median" else
               "scored as the authors do (scale = shift = 0 where the fit is ill-posed; --fallback median aligns "
               "them by median scaling instead, --align median scores every image so)")
        warnings.warn(f"{len(degenerate)} of {len(items)} images had a degenerate {cfg.align} fit, {how}: "
                      f"{[d['index'] for d in degenerate][:20]}", EvalWarning, stacklevel=2)
    capped = [it for it in items if it.cloud_stride is not None and it.cloud_stride > cfg.cloud_stride]
    if capped:
        warnings.warn(f"{len(capped)} of {len(items)} images have more than {cfg.cloud_max_points:,} valid pixels; "
                      f"their point-cloud metrics used a stride of up to {max(it.cloud_stride for it in capped)} "
                      f"(the cap is cloud_max_points, --cloud-max-points): {[it.index for it in capped][:20]}",
                      EvalWarning, stacklevel=2)
    scored = [it for it in items if it.status != "empty"]
    if not scored:
        nonfinite = int(sum(not np.isfinite(p).any() for p in preds))
        why = (f"{nonfinite} of {len(preds)} predictions are entirely NaN/inf" if nonfinite else
               f"e.g. image {skipped[0]['index']}: {skipped[0]['reason']}" if skipped else "no images")
        raise NothingScored(f"no image could be scored ({len(items)} of {len(items)} without a valid pixel; {why})")
    strides = [it.cloud_stride for it in scored if it.cloud_stride is not None]
    keys = list(dict.fromkeys(k for it in scored for k in it.metrics))
    mean = {k: float(np.mean([it.metrics[k] for it in scored if k in it.metrics])) for k in keys}
    std = {k: float(np.std([it.metrics[k] for it in scored if k in it.metrics])) for k in keys}
    return {
        "dataset": targets.dataset,
        "protocol": cfg.protocol,
        "align": cfg.align if isinstance(cfg.align, str) else float(cfg.align),
        "metrics": mean,
        "std": std,
        "n_images": len(items),
        "n_scored": len(scored),
        "skipped": skipped,
        "degenerate": degenerate,
        "cloud_stride_used": max(strides) if strides else None,
        "config": asdict(cfg),
        "units": {k: UNITS.get(k, UNITS.get(k.removesuffix("_edges"), "")) for k in keys},
        "per_image": [{"index": it.index, "status": it.status, "scale": it.scale, "shift": it.shift,
                       "n_pixels": it.n_pixels, "cloud_stride": it.cloud_stride,
                       **({"edge_scale": it.edge_scale, "edge_shift": it.edge_shift} if it.edge_scale is not None
                          else {}), **it.metrics} for it in items],
        "seconds": time.perf_counter() - t0,
    }
