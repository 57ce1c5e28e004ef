import itertools

import numpy as np
import pytest

from kbr.eval.geometry import backproject, intrinsics
from kbr.eval.metrics import (
    CLOUD_KEYS,
    CLOUD_MAX_POINTS,
    DEPTH_KEYS,
    cloud_stride,
    depth_metrics,
    nn_distances,
    pointcloud_metrics,
    precision_recall_f,
)


def test_perfect_prediction():
    t = np.random.default_rng(0).uniform(1, 50, 500)
    m = depth_metrics(t, t)
    assert set(m) == set(DEPTH_KEYS)
    for k in ("abs_rel", "sq_rel", "sq_rel_eigen", "rmse", "log_rmse", "mae", "inv_rmse", "log_si"):
        assert m[k] == pytest.approx(0, abs=1e-9)
    assert m["delta_1.25"] == m["delta_1.25^2"] == m["delta_1.25^3"] == 100


def test_constant_scale_error_hand_computed():
    t = np.array([1.0, 2.0, 4.0, 10.0])
    m = depth_metrics(1.1 * t, t)
    assert m["abs_rel"] == pytest.approx(10.0)
    assert m["sq_rel"] == pytest.approx(1.0)  # 100 * 0.1^2
    assert m["sq_rel_eigen"] == pytest.approx(0.01 * t.mean())  # mean((0.1 t)^2 / t), monodepth2's SqRel
    assert m["mae"] == pytest.approx(0.1 * t.mean())
    assert m["rmse"] == pytest.approx(0.1 * np.sqrt(np.mean(t**2)))
    assert m["log_rmse"] == pytest.approx(100 * np.log(1.1))
    assert m["log_si"] == pytest.approx(0, abs=1e-6)  # a constant scale is invisible to the SI log error
    assert m["inv_rmse"] == pytest.approx(1000 * np.sqrt(np.mean((1 / (1.1 * t) - 1 / t) ** 2)))
    assert m["delta_1.25"] == 100
    m = depth_metrics(1.5 * t, t)
    assert (m["delta_1.25"], m["delta_1.25^2"], m["delta_1.25^3"]) == (0, 100, 100)


def test_depth_metrics_errors():
    with pytest.raises(ValueError, match="no valid"):
        depth_metrics(np.array([]), np.array([]))
    with pytest.raises(ValueError, match="positive"):
        depth_metrics(np.array([0.0]), np.array([1.0]))
    with pytest.raises(ValueError, match="differ"):
        depth_metrics(np.ones(2), np.ones(3))


def brute_force_nn(a, b):
    return np.array([min(np.linalg.norm(p - q) for q in b) for p in a])


def test_f_score_matches_brute_force_on_small_clouds():
    rng = np.random.default_rng(4)
    K = intrinsics(20, 20, 6, 5)
    target = rng.uniform(1, 3, (10, 12))
    pred = target * (1 + 0.05 * rng.standard_normal(target.shape))
    mask = rng.random(target.shape) > 0.3
    m = pointcloud_metrics(pred, target, mask, K)
    assert set(m) == set(CLOUD_KEYS)
    a, b = backproject(pred, K, mask), backproject(target, K, mask)
    da, db = brute_force_nn(a, b), brute_force_nn(b, a)
    for th, key in ((0.05, "f_score_5"), (0.10, "f_score_10"), (0.20, "f_score_20")):
        p, r = np.mean(da < th), np.mean(db < th)
        assert m[key] == pytest.approx(100 * 2 * p * r / (p + r) if p + r else 0)
    assert m["precision_10"] == pytest.approx(100 * np.mean(da < 0.1))
    assert m["recall_10"] == pytest.approx(100 * np.mean(db < 0.1))
    assert m["chamfer"] == pytest.approx(da.mean() + db.mean())
    assert 0 < m["f_score_5"] < m["f_score_10"] < m["f_score_20"] <= 100


def test_nn_distances_and_prf():
    a = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    d = nn_distances(a + 0.01, a)
    assert np.allclose(d, np.sqrt(3) * 0.01)
    with pytest.raises(ValueError, match="empty"):
        nn_distances(a, a[:0])
    assert precision_recall_f(np.array([0.0, 1.0]), np.array([0.0, 0.0]), 0.5) == pytest.approx((50, 100, 200 / 3))
    assert precision_recall_f(np.ones(3), np.ones(3), 0.5) == (0, 0, 0)


def test_pointcloud_perfect_and_stride():
    K = intrinsics(30, 30, 10, 8)
    t = np.random.default_rng(2).uniform(2, 4, (16, 20))
    m = pointcloud_metrics(t, t, np.ones_like(t, dtype=bool), K, stride=3)
    assert m["f_score_5"] == 100 and m["chamfer"] == 0
    with pytest.raises(ValueError, match="stride"):
        pointcloud_metrics(t, t, np.ones_like(t, dtype=bool), K, stride=0)
    with pytest.raises(ValueError, match="no valid"):
        pointcloud_metrics(t, t, np.zeros_like(t, dtype=bool), K)


def test_bounded_query_is_exact_within_the_bound():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(7)
    dst = rng.uniform(0, 2, (4000, 3))
    src = rng.uniform(-0.5, 2.5, (3000, 3))  # many queries well outside the reference cloud
    today, _ = cKDTree(dst).query(src, k=1)  # scipy's default tree, unbounded: what scoring did before
    for bound in (0.05, 0.2):
        bounded = nn_distances(src, dst, upper_bound=bound)
        near = today < bound
        assert 0 < near.sum() < len(src)
        assert np.array_equal(bounded[near], today[near])
        assert np.isinf(bounded[today > bound]).all()
    assert np.array_equal(nn_distances(src, dst), today)


def test_pointcloud_metrics_identical_to_the_unbounded_computation():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(5)
    K = intrinsics(40, 40, 20, 15)
    target = rng.uniform(2, 6, (30, 40))
    mask = rng.random(target.shape) > 0.2
    for pred in (target * (1 + 0.03 * rng.standard_normal(target.shape)), np.full_like(target, 4.0)):
        a, b = backproject(pred, K, mask), backproject(target, K, mask)
        for stride in (1, 3):
            da, _ = cKDTree(b).query(a[::stride], k=1)
            db, _ = cKDTree(a).query(b[::stride], k=1)
            m = pointcloud_metrics(pred, target, mask, K, stride=stride)
            expected = {}
            for th, cm in ((0.05, 5), (0.10, 10), (0.20, 20)):
                expected[f"f_score_{cm}"] = precision_recall_f(da, db, th)[2]
            expected["precision_10"], expected["recall_10"] = precision_recall_f(da, db, 0.10)[:2]
            expected["chamfer"] = float(da.mean() + db.mean())
            assert m == expected  # bit-identical, chamfer included
            fast = pointcloud_metrics(pred, target, mask, K, stride=stride, chamfer=False)
            assert fast == {k: v for k, v in expected.items() if k != "chamfer"}


def test_cloud_stride_cap_rule():
    assert CLOUD_MAX_POINTS == 2**21
    for h, w in ((192, 640), (480, 640), (376, 1242), (436, 1024), (768, 1024), (900, 1600), (1080, 1920)):
        assert cloud_stride(h * w) == 1  # the benchmarks, dense, at the default stride: exact
        assert cloud_stride(h * w, stride=4) == 4  # a requested stride is kept
    assert cloud_stride(CLOUD_MAX_POINTS + 1) == 2 and cloud_stride(2160 * 3840) == 4
    assert cloud_stride(10_001, max_points=1000) == 11 and cloud_stride(10_001, 20, max_points=1000) == 20
    assert cloud_stride(10**9, max_points=None) == 1
    with pytest.raises(ValueError, match="stride"):
        cloud_stride(10, stride=0)
    with pytest.raises(ValueError, match="max_points"):
        cloud_stride(10, max_points=0)


def authors_pointcloud(pred, target, mask, K):
    """src/core/metrics.py metrics_pointcloud, written from the authors' code: every second point of each cloud
    against the other (_chamfer_dist), float32 distances, F = 2PR / (P + R + 1e-5), 0 if P and R < 1e-3."""
    from scipy.spatial import cKDTree

    a, b = backproject(pred, K, mask), backproject(target, K, mask)
    pred_nn = cKDTree(b).query(a[::2], k=1)[0].astype(np.float32)
    target_nn = cKDTree(a).query(b[::2], k=1)[0].astype(np.float32)
    out = {"chamfer": float(pred_nn.mean() + target_nn.mean())}
    for th in (0.05, 0.1, 0.2):
        P, R = (pred_nn < th).mean(), (target_nn < th).mean()
        out[f"f_score_{round(th * 100)}"] = 0.0 if (P < 1e-3 and R < 1e-3) else 100 * 2 * P * R / (P + R + 1e-5)
        if th == 0.1:
            out["precision_10"], out["recall_10"] = 100 * P, 100 * R
    return out


def test_kbr_pointcloud_metrics_are_the_authors():
    rng = np.random.default_rng(11)
    K = intrinsics(40, 40, 20, 15)
    target = rng.uniform(2, 6, (30, 40))
    mask = rng.random(target.shape) > 0.2
    for pred in (target * (1 + 0.03 * rng.standard_normal(target.shape)), target, np.full_like(target, 40.0)):
        m = pointcloud_metrics(pred, target, mask, K, stride=2, protocol="kbr")
        assert m == pytest.approx(authors_pointcloud(pred, target, mask, K), rel=1e-12, abs=1e-12)
    assert pointcloud_metrics(target, target, mask, K, stride=2, protocol="kbr")["f_score_10"] < 100  # the 1e-5
    far = pointcloud_metrics(np.full_like(target, 40.0), target, mask, K, stride=2, protocol="kbr")
    assert far["f_score_5"] == 0 and far["precision_10"] == 0  # P and R below 1e-3: F = 0, as there


def test_cloud_distances_in_tree_order_are_every_point_in_pixel_order():
    from scipy.spatial import cKDTree

    from kbr.eval.metrics import cloud_distances

    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 3, (2001, 3)), rng.uniform(0, 3, (1500, 3))
    for stride in (1, 2, 5):
        da, db = cloud_distances(a, b, stride)
        assert np.array_equal(da, cKDTree(b).query(a[::stride])[0])
        assert np.array_equal(db, cKDTree(a).query(b[::stride])[0])
        near_a, _ = cloud_distances(a, b, stride, exact=False)
        close = da <= 0.2
        assert np.array_equal(near_a[close], da[close]) and np.isinf(near_a[~close]).all()


def _scenes():
    """(name, pred, target, mask, K): random and structured scenes, masked pixels and far outliers included."""
    from kbr.eval.synth.planes import render_scene

    rng = np.random.default_rng(21)
    K = intrinsics(40, 40, 20, 15)
    target = rng.uniform(2, 6, (30, 40))
    mask = rng.random(target.shape) > 0.2
    yield "random", target * (1 + 0.03 * rng.standard_normal(target.shape)), target, mask, K
    yield "perfect", target.copy(), target, mask, K  # every bound is 0
    yield "constant", np.full_like(target, 4.0), target, mask, K
    _, depth, Ks = render_scene(2, (48, 80), seed=3)
    for i, (t, Ki) in enumerate(zip(depth.astype(np.float64), Ks)):
        v, u = np.indices(t.shape)
        p = t * (1 + 0.1 * np.sin(u / 7.0 + i) * np.cos(v / 5.0))  # a smooth error field, as a network's
        out = rng.random(t.shape) < 0.02  # flying pixels far away, in both clouds
        p = np.where(out, rng.uniform(200, 500, t.shape), p)
        t = np.where(rng.random(t.shape) < 0.02, rng.uniform(0.05, 0.2, t.shape), t)
        m = (rng.random(t.shape) > 0.1) & (t < 25)  # holes and a max depth: both clouds lose those pixels
        yield f"planes {i}", p, t, m, Ki


def test_search_is_the_plain_exact_query_bit_for_bit():
    from scipy.spatial import cKDTree

    from kbr.eval.metrics import cloud_distances

    for name, pred, target, mask, K in _scenes():
        a, b = backproject(pred, K, mask), backproject(target, K, mask)
        for stride in (1, 2, 3):
            plain = cKDTree(b).query(a[::stride], k=1)[0], cKDTree(a).query(b[::stride], k=1)[0]
            if name.startswith("planes"):  # the outliers: points far beyond the F-Score thresholds, both ways
                assert (plain[0] > 50).any() and (plain[1] > 1).any()
            fast = cloud_distances(a, b, stride)
            assert all(np.array_equal(f, q) for f, q in zip(fast, plain)), (name, stride)
            near = cloud_distances(a, b, stride, exact=False)
            for n, q in zip(near, plain):
                close = q < 0.2
                assert np.array_equal(n[close], q[close]) and np.isinf(n[~close]).all(), (name, stride)


def plain_cloud_distances(pts_pred, pts_target, stride=1, workers=-1, exact=True):
    """The original search: per direction scipy's default tree on the other cloud, queries in pixel order."""
    from scipy.spatial import cKDTree

    bound = np.inf if exact else 0.2 * (1 + 1e-9)
    return tuple(cKDTree(dst).query(src[::stride], k=1, workers=workers, distance_upper_bound=bound)[0]
                 for src, dst in ((pts_pred, pts_target), (pts_target, pts_pred)))


def test_pointcloud_metrics_are_the_plain_query_bit_for_bit(monkeypatch):
    import kbr.eval.metrics as metrics_module

    searches = {"plain": plain_cloud_distances, "tree order": metrics_module.cloud_distances}
    for name, pred, target, mask, K in _scenes():
        for protocol, stride, chamfer in (("kbr", 2, True), ("corrected", 1, True), ("kbr", 2, False)):
            got = {}
            for search, fn in searches.items():
                monkeypatch.setattr(metrics_module, "cloud_distances", fn)
                got[search] = pointcloud_metrics(pred, target, mask, K, stride=stride, chamfer=chamfer,
                                                 protocol=protocol)
            assert got["plain"] == got["tree order"], (name, protocol, chamfer)  # bit for bit


def test_cloud_distances_on_any_thread_count():
    from scipy.spatial import cKDTree

    from kbr.eval.metrics import QUERY_CHUNK, cloud_distances, search_threads

    rng = np.random.default_rng(9)
    a, b = rng.uniform(0, 3, (3 * QUERY_CHUNK + 5, 3)), rng.uniform(0, 3, (2 * QUERY_CHUNK, 3))
    plain = cKDTree(b).query(a[::2])[0], cKDTree(a).query(b[::2])[0]
    for workers in (1, 2, 3, -1):
        got = cloud_distances(a, b, 2, workers)
        assert all(np.array_equal(g, w) for g, w in zip(got, plain)), workers
    assert search_threads(3) == 3 and search_threads(-1) >= 1
    with pytest.raises(ValueError, match="workers"):
        cloud_distances(a, b, workers=0)
    with pytest.raises(ValueError, match="empty"):
        cloud_distances(a, b[:0], workers=2)
