import itertools

import numpy as np
import pytest

from eval.geometry import backproject, intrinsics
from eval.metrics import CLOUD_KEYS, DEPTH_KEYS, depth_metrics, nn_distances, pointcloud_metrics, precision_recall_f


def test_perfect_prediction():
    t = np.random.default_rng(0).uniform(1, 50, 500)
    m = depth_metrics(t, t)
    assert set(m) == set(DEPTH_KEYS)
    for k in ("abs_rel", "sq_rel", "rmse", "log_rmse", "mae", "inv_rmse", "log_si"):
        assert m[k] == pytest.approx(0, abs=1e-9)
    assert m["delta_1.25"] == m["delta_1.25^2"] == m["delta_1.25^3"] == 100


def test_constant_scale_error_hand_computed():
    t = np.array([1.0, 2.0, 4.0, 10.0])
    m = depth_metrics(1.1 * t, t)
    assert m["abs_rel"] == pytest.approx(10.0)
    assert m["sq_rel"] == pytest.approx(1.0)  # 100 * 0.1^2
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
