"""The SYNS-Patches edge metrics (eval/edges.py) and their Canny detector."""

import numpy as np
import pytest

from kbr.eval.edges import canny, edge_metrics


def test_canny_finds_a_step_and_nothing_in_flat_or_border_regions():
    img = np.zeros((40, 60), np.float32)
    img[:, 30:] = 1.0  # a vertical step between columns 29 and 30
    edges = canny(img, sigma=1.0)
    cols = np.nonzero(edges.any(axis=0))[0]
    assert set(cols) <= {29, 30} and edges[1:-1, cols].all(axis=0).any()
    assert not edges[0].any() and not edges[-1].any()  # the outer ring is never an edge
    assert not canny(np.full((20, 20), 3.0, np.float32)).any()
    assert not canny(0.05 * img).any()  # below the low threshold (0.1 on the gradient magnitude)


def test_canny_matches_scikit_image():
    skimage = pytest.importorskip("skimage.feature")
    rng = np.random.default_rng(0)
    for img in (rng.random((50, 70)).astype(np.float32), rng.random((33, 41)),
                np.log(np.where(np.arange(64)[None] < 32, 5.0, 20.0) + np.zeros((48, 64))).astype(np.float32)):
        assert np.array_equal(canny(img, sigma=1), skimage.canny(img, sigma=1))


def test_edge_metrics_definitions():
    h, w = 40, 60
    target = np.full((h, w), 20.0, np.float32)
    target[:, 30:] = 5.0
    gt_edges = canny(np.log(target))
    m = edge_metrics(target.copy(), target, gt_edges)
    assert m["edge_acc"] == 0 and m["edge_comp"] == 0 and m["dir_acc"] == 100
    shifted = np.full((h, w), 20.0, np.float32)
    shifted[:, 33:] = 5.0  # the predicted boundary 3 px off
    m = edge_metrics(shifted, target, gt_edges)
    assert m["edge_acc"] == pytest.approx(3, abs=1) and m["edge_comp"] == pytest.approx(3, abs=1)
    assert m["dir_over"] == pytest.approx(100 * 3 / w)  # columns 30-32: only the target is nearer than 10 m
    far = np.full((h, w), 20.0, np.float32)  # no predicted edge: both are 10 px, as the authors'
    assert edge_metrics(far, target, gt_edges)["edge_acc"] == 10 == edge_metrics(far, target, gt_edges)["edge_comp"]
    # invalid target pixels (depth 0) count as "nearer than 10 m" over all pixels (kbr), not over the valid ones
    holes = target.copy()
    holes[:10] = 0
    valid = holes > 0
    over_all = edge_metrics(far, holes, gt_edges)["dir_over"]
    assert over_all == pytest.approx(100 * (h * 30 + 10 * 30) / (h * w))  # the holes count as target <= 10 m
    assert edge_metrics(far, holes, gt_edges, valid=valid)["dir_over"] == pytest.approx(50)
