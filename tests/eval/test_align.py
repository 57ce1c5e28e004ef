import numpy as np
import pytest

from kbr.eval.align import DegenerateAlignment, align, fit_lsqr, fit_median, parse_align


def test_fit_lsqr_recovers_scale_and_shift_exactly():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.1, 2, 1000)
    scale, shift = fit_lsqr(x, 3.5 * x + 0.25)
    assert scale == pytest.approx(3.5, rel=1e-12) and shift == pytest.approx(0.25, rel=1e-10)


def test_fit_lsqr_degenerate_cases_raise():
    with pytest.raises(DegenerateAlignment, match="constant"):
        fit_lsqr(np.full(100, 0.7), np.linspace(0.1, 1, 100))
    with pytest.raises(DegenerateAlignment, match=">= 2"):
        fit_lsqr(np.array([1.0]), np.array([1.0]))
    with pytest.raises(DegenerateAlignment, match="anti-correlated"):
        x = np.linspace(0.1, 1, 50)
        fit_lsqr(x, 2 - x)
    with pytest.raises(ValueError, match="differ"):
        fit_lsqr(np.ones(3), np.ones(4))


def test_fit_median():
    assert fit_median(np.array([1.0, 2, 3]), np.array([2.0, 4, 6])) == pytest.approx(2)
    with pytest.raises(DegenerateAlignment):
        fit_median(np.array([]), np.array([]))


def test_parse_align():
    assert parse_align("lsqr") == "lsqr" and parse_align("median") == "median"
    assert parse_align("none") == 1.0 and parse_align("5.4") == 5.4 and parse_align(2) == 2.0
    for bad in ("mean", "-1", "0", "nan"):
        with pytest.raises(ValueError):
            parse_align(bad)


def test_align_modes_return_depth():
    depth = np.random.default_rng(1).uniform(1, 10, (8, 8)).astype(np.float32)
    mask = np.ones_like(depth, dtype=bool)
    disp = 0.5 / depth + 0.1  # a known scale and shift in disparity space
    out, scale, shift = align(disp, depth, mask, "lsqr")
    assert np.allclose(out, depth, rtol=1e-4) and scale == pytest.approx(2, rel=1e-4)
    out, scale, _ = align(1 / (3 * depth), depth, mask, "median")
    assert np.allclose(out, depth, rtol=1e-5) and scale == pytest.approx(1 / 3, rel=1e-5)
    out, scale, shift = align(1 / depth, depth, mask, 2.0)
    assert np.allclose(out, 2 * depth) and (scale, shift) == (2.0, 0.0)
