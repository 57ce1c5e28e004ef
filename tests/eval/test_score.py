import numpy as np
import pytest

from kbr.eval.score import EvalWarning, ScoreConfig, resize_to, score, score_item, valid_mask
from kbr.eval.targets import Targets


def test_perfect_prediction_all_alignments(scene):
    _, depth, K = scene
    for align in ("lsqr", "median", "none"):
        r = score(1 / depth, Targets(depth, K), ScoreConfig(align=align, protocol="corrected"))
        assert r["n_scored"] == len(depth) and not r["skipped"] and not r["degenerate"]
        assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-3)
        assert r["metrics"]["f_score_5"] == pytest.approx(100)
        assert r["metrics"]["chamfer"] == pytest.approx(0, abs=1e-4)


def test_constant_scale_error(scene):
    _, depth, K = scene
    pred = 1 / (1.2 * depth)  # 20% too far everywhere
    r = score(pred, Targets(depth, K), ScoreConfig(align="none", cloud=False))
    assert r["metrics"]["abs_rel"] == pytest.approx(20, rel=1e-4)
    assert r["metrics"]["delta_1.25"] == 100 and r["metrics"]["log_si"] == pytest.approx(0, abs=1e-3)
    r = score(pred, Targets(depth, K), ScoreConfig(align=1 / 1.2, cloud=False))  # the known scale undoes it
    assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-3)
    r = score(pred, Targets(depth, K), ScoreConfig(align="median", cloud=False))
    assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-3)
    assert r["per_image"][0]["scale"] == pytest.approx(1 / 1.2, rel=1e-5)


def test_lsqr_recovers_known_disparity_shift(scene):
    _, depth, K = scene
    pred = 3.0 / depth + 0.4  # scale and shift in disparity space: median scaling cannot undo this
    r = score(pred, Targets(depth, K), ScoreConfig(align="lsqr", protocol="corrected"))
    assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-3)
    assert r["metrics"]["f_score_5"] == pytest.approx(100)
    for item in r["per_image"]:
        assert item["scale"] == pytest.approx(1 / 3, rel=1e-4)
        assert item["shift"] == pytest.approx(-0.4 / 3, rel=1e-3)
    assert score(pred, Targets(depth, K), ScoreConfig(align="median"))["metrics"]["abs_rel"] > 5


def test_invalid_pixels_ignored(scene):
    _, depth, K = scene
    holes = depth.copy()
    holes[:, ::3] = 0  # no ground truth in every third column
    holes[:, :, :5] = 500  # beyond max_depth
    pred = 1 / depth
    pred[:, ::3] = np.random.default_rng(0).uniform(0, 100, pred[:, ::3].shape)  # garbage where invalid
    pred[:, :, :5] = 7.0
    r = score(pred, Targets(holes, K), ScoreConfig(max_depth=80.0))
    assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-3)
    assert r["per_image"][0]["n_pixels"] == int(((holes[0] > 0) & (holes[0] < 80)).sum())


def test_empty_mask_skipped_with_warning(scene):
    _, depth, K = scene
    d = depth.copy()
    d[1] = 0
    with pytest.warns(EvalWarning, match=r"1 of 4 images skipped.*\[1\]"):
        r = score(1 / depth, Targets(d, K), ScoreConfig())
    assert r["n_scored"] == 3 and r["skipped"][0]["index"] == 1
    assert r["per_image"][1]["status"] == "empty" and r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-3)


def test_degenerate_fit_is_scored_as_the_authors_and_flagged(scene):
    _, depth, K = scene
    pred = 1 / depth
    pred[2] = 0.3  # a constant prediction: least squares is ill-posed
    with pytest.warns(EvalWarning, match="degenerate lsqr fit, scored as the authors do.*--fallback median"):
        r = score(pred, Targets(depth, K), ScoreConfig(cloud=False, protocol="corrected"))
    assert [d["index"] for d in r["degenerate"]] == [2] and "scale = shift = 0" in r["degenerate"][0]["reason"]
    item = r["per_image"][2]
    # scale = shift = 0 as the authors' evaluator: the prediction collapses to min_depth, never median-scaled
    assert item["status"] == "degenerate" and item["scale"] == 0 and item["shift"] == 0
    assert item["abs_rel"] == pytest.approx(100 * np.mean(1 - 1e-3 / depth[2]), rel=1e-6)
    with pytest.warns(EvalWarning, match="aligned with median scaling"):
        med = score(pred, Targets(depth, K), ScoreConfig(cloud=False, protocol="corrected", fallback="median"))
    assert med["per_image"][2]["status"] == "degenerate" and med["per_image"][2]["abs_rel"] < 100
    assert "--fallback median" in med["degenerate"][0]["reason"] and med["config"]["fallback"] == "median"
    with pytest.raises(ValueError, match="fallback"):
        ScoreConfig(fallback="mean")


def test_kbr_lsqr_is_the_authors_normal_equations(scene):
    from kbr.eval.align import fit_lsqr_kbr

    _, depth, K = scene
    pred = 1 / depth
    pred[1] = 0.3  # constant: flagged, scored as the authors' fit comes out
    pred[2] = 0.1 + 0.02 * depth[2]  # grows with depth: anti-correlated with the target's disparity
    with pytest.warns(EvalWarning, match="degenerate"):
        r = score(pred, Targets(depth, K), ScoreConfig(cloud=False, protocol="kbr"))
    assert r["per_image"][0]["status"] == "ok" and r["per_image"][0]["abs_rel"] == pytest.approx(0, abs=1e-3)
    assert r["per_image"][1]["status"] == "degenerate" and "constant" in r["degenerate"][0]["reason"]
    anti = r["per_image"][2]
    assert anti["status"] == "degenerate" and anti["scale"] < 0  # applied as fitted, not replaced
    assert "anti-correlated" in r["degenerate"][1]["reason"]
    # the fit itself: inv(A) @ b on float32 sums, as src/core/evaluator.py _align_lsqr
    x = np.random.default_rng(0).uniform(0.1, 2, 500).astype(np.float32)
    a, b = fit_lsqr_kbr(x, 2.5 * x + 0.1)
    assert a == pytest.approx(2.5, rel=1e-5) and b == pytest.approx(0.1, rel=1e-4)
    with pytest.raises(Exception, match="det"):
        fit_lsqr_kbr(np.zeros(10, np.float32), np.ones(10, np.float32))


def test_resize_and_clip(scene):
    _, depth, K = scene
    small = (1 / depth)[:, ::2, ::2]
    assert resize_to(small[0], depth.shape[1:]).shape == depth.shape[1:]
    r = score(small, Targets(depth, K), ScoreConfig())
    assert r["metrics"]["abs_rel"] < 10
    item = score_item(np.full((4, 4), 1e-6), np.full((4, 4), 5.0), K[0], ScoreConfig(align="none", max_depth=10,
                                                                                      cloud=False))
    assert item.metrics["abs_rel"] == pytest.approx(100.0)  # predicted 1e6 m, clipped to max_depth 10


def test_crop_mask_applied():
    d = np.ones((480, 640), np.float32)
    assert valid_mask(d, ScoreConfig(crop="nyud")).sum() == (471 - 45) * (601 - 41)
    assert valid_mask(d, ScoreConfig(crop="none")).all()


def test_config_and_shape_errors(scene):
    _, depth, K = scene
    with pytest.raises(ValueError):
        ScoreConfig(align="mean")
    with pytest.raises(ValueError, match="max_depth"):
        ScoreConfig(min_depth=1, max_depth=0.5)
    with pytest.raises(ValueError, match="unknown crop"):
        ScoreConfig(crop="garg")
    with pytest.raises(ValueError, match="predictions for"):
        score(1 / depth[:2], Targets(depth, K), ScoreConfig())
    with pytest.raises(ValueError, match=r"\(N, h, w\)"):
        score(1 / depth[0], Targets(depth, K), ScoreConfig())


def test_edges_add_edge_metrics(scene):
    _, depth, K = scene
    edge = np.zeros(depth.shape, bool)
    edge[:, 10:20] = True
    r = score(1 / depth, Targets(depth, K, edge=edge), ScoreConfig(cloud=False))
    assert r["metrics"]["abs_rel_edges"] == pytest.approx(0, abs=1e-3)


def test_jobs_give_the_same_result(scene):
    _, depth, K = scene
    pred = 2.0 / depth + 0.05 * np.sin(np.arange(depth.shape[2]))
    one = score(pred, Targets(depth, K), ScoreConfig())
    two = score(pred, Targets(depth, K), ScoreConfig(), jobs=2)
    assert one["metrics"] == pytest.approx(two["metrics"])


def test_point_cap_raises_the_stride_and_says_so(scene):
    _, depth, K = scene  # 48x96 = 4608 valid pixels per image
    pred = 2.0 / depth + 0.05 * np.sin(np.arange(depth.shape[2]))
    exact = ScoreConfig(protocol="corrected")
    r = score(pred, Targets(depth, K), exact)
    assert r["cloud_stride_used"] == 1 and {it["cloud_stride"] for it in r["per_image"]} == {1}
    with pytest.warns(EvalWarning, match=r"4 of 4 images have more than 1,000 valid pixels.*stride of up to 5"):
        capped = score(pred, Targets(depth, K), ScoreConfig(cloud_max_points=1000, protocol="corrected"))
    assert capped["cloud_stride_used"] == 5 and [it["cloud_stride"] for it in capped["per_image"]] == [5] * 4
    assert capped["config"]["cloud_max_points"] == 1000 and capped["config"]["cloud_stride"] == 1
    strided = score(pred, Targets(depth, K), ScoreConfig(cloud_stride=5, protocol="corrected"))
    assert capped["metrics"] == strided["metrics"]
    assert score(pred, Targets(depth, K), ScoreConfig(cloud=False))["cloud_stride_used"] is None
    kbr = score(pred, Targets(depth, K), ScoreConfig())  # the authors' every-second point
    assert kbr["cloud_stride_used"] == 2 and kbr["config"]["cloud_stride"] == 2 and kbr["protocol"] == "kbr"
    with pytest.raises(ValueError, match="cloud_max_points"):
        ScoreConfig(cloud_max_points=0)


def test_no_chamfer_keeps_the_f_scores(scene):
    _, depth, K = scene
    pred = np.full_like(depth, 0.3)  # degenerate lsqr: the prediction collapses, most points far off
    for protocol in ("kbr", "corrected"):
        with pytest.warns(EvalWarning, match="degenerate"):
            full = score(pred, Targets(depth, K), ScoreConfig(protocol=protocol))
            fast = score(pred, Targets(depth, K), ScoreConfig(chamfer=False, protocol=protocol))
        assert "chamfer" in full["metrics"] and "chamfer" not in fast["metrics"]
        assert fast["metrics"] == {k: v for k, v in full["metrics"].items() if k != "chamfer"}


def test_resize_is_the_authors_cv2_linear_both_ways():
    """src/core/evaluator.py ``upsample``: cv2.resize INTER_LINEAR, which never antialiases (PIL's bilinear does)."""
    cv2 = pytest.importorskip("cv2")
    from PIL import Image

    rng = np.random.default_rng(0)
    pred = rng.uniform(0.01, 10, (960, 1280)).astype(np.float32)  # a model run at twice the ground truth's size
    ref = cv2.resize(pred, (640, 480), interpolation=cv2.INTER_LINEAR)
    ours = resize_to(pred, (480, 640))
    assert ours.dtype == np.float32 and np.array_equal(ours, ref)
    pil = np.asarray(Image.fromarray(pred).resize((640, 480), Image.Resampling.BILINEAR), np.float32)
    assert np.abs(pil - ref).max() > 1.0  # PIL averages 4x4 pixels here, cv2 2x2
    for (h, w), (H, W) in (((192, 640), (375, 1242)), ((37, 53), (80, 160)), ((100, 100), (30, 31))):
        x = rng.uniform(1, 2, (h, w)).astype(np.float32)
        # OpenCV's own arithmetic to one float32 ulp; its wheels' IPP routine within 2e-5
        np.testing.assert_allclose(resize_to(x, (H, W)), cv2.resize(x, (W, H), interpolation=cv2.INTER_LINEAR),
                                   rtol=3e-5)


def test_a_larger_prediction_scores_as_the_authors_evaluator(scene):
    """A noisy 960x1280 prediction against 480x640 ground truth: the AbsRel of the authors' evaluator."""
    cv2 = pytest.importorskip("cv2")
    from kbr.eval.synth.planes import render_scene

    _, gt, K = render_scene(1, (480, 640), seed=3)
    _, hi, _ = render_scene(1, (960, 1280), seed=3)
    pred = (np.exp(np.random.default_rng(0).normal(0, 0.5, hi[0].shape)) / hi[0]).astype(np.float32)
    # their pipeline: cv2 resize, mask, least squares on the normal equations in disparity, clip, AbsRel in %
    p = cv2.resize(pred, (640, 480), interpolation=cv2.INTER_LINEAR)
    m = (gt[0] > 1e-3) & (gt[0] < 100) & (p > 0)
    x, y = p[m].astype(np.float64), 1 / gt[0][m].astype(np.float64)
    a, b = np.linalg.solve([[(x * x).sum(), x.sum()], [x.sum(), m.sum()]], [(x * y).sum(), y.sum()])
    theirs = 100 * np.mean(np.abs(np.clip(1 / (a * x + b), 1e-3, 100) - gt[0][m]) / gt[0][m])
    ours = score_item(pred, gt[0], K[0], ScoreConfig(cloud=False, max_depth=100.0)).metrics["abs_rel"]
    assert ours == pytest.approx(theirs, rel=1e-4) and ours == pytest.approx(21.13, abs=0.01)  # PIL gave 13.06
