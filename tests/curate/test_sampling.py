from fractions import Fraction

import pytest

from kbr.curate.sampling import assign_splits, exact, grid_window, kept_blocks


def test_grid_window_is_exact_on_decimal_trims():
    w = grid_window(Fraction(1200), exact(300), exact(300), Fraction(10))
    assert (w.start, w.stop) == (3000, 9000)  # t = 300.0 .. 899.9
    w = grid_window(Fraction(10), exact("0.15"), exact(0), Fraction(10))
    assert w.start == 2  # first tick at or after 0.15 s is 0.2 s
    assert len(grid_window(Fraction(500), exact(300), exact(300), Fraction(10))) == 0


def test_kept_blocks_follow_i_mod_every():
    w = grid_window(Fraction(100), Fraction(30), Fraction(0), Fraction(10))  # 700 grid frames
    blocks = kept_blocks(w, Fraction(10), 100, 250)
    assert [len(b) for b in blocks] == [100, 100, 100]
    kept_i = [t.i for b in blocks for t in b]
    assert kept_i == [i for i in range(700) if i % 250 < 100]
    assert all(t.segment == t.i // 250 for b in blocks for t in b)
    assert blocks[1][0].frame == 300 + 250 and blocks[1][0].t == Fraction(55)  # t = trim + i / fps


def test_partial_last_block_and_bad_params():
    blocks = kept_blocks(range(0, 260), Fraction(10), 100, 250)
    assert [len(b) for b in blocks] == [100, 10]
    with pytest.raises(ValueError, match="keep <= every"):
        kept_blocks(range(10), Fraction(10), 5, 4)


@pytest.mark.parametrize("n", [0, 50, 300, 1000, 2000, 12345])
def test_kbr_split_rule(n):
    labels = assign_splits(n)
    m = int(Fraction(9, 10) * n)
    assert len(labels) == n
    assert labels.count("train") == max(0, m - 100)
    assert labels.count("val") == max(0, n - (m + 100))
    # order: train, then gap, then val, and at least 200 frames (or all) between train and val
    assert labels == sorted(labels, key=["train", "gap", "val"].index)
    if labels.count("val") and labels.count("train"):
        assert labels.count("gap") == 200


def test_split_exact_counts_for_2000():
    labels = assign_splits(2000)
    assert labels[:1700] == ["train"] * 1700 and labels[1700:1900] == ["gap"] * 200 and labels[1900:] == ["val"] * 100
