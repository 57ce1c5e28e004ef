"""The authors' use of their datasets: test frames as supports, one K per Mannequin clip (real imports, no mocks)."""

from __future__ import annotations

import pytest

from kbr.train.config import load_config
from kbr.train.data import DataError
from kbr.train.loader import build_datasets
from tests.curate.test_import import make_kitti, make_mannequin, run

LEFT = "2011_09_26_drive_0001_sync_02"  # its frame 5 is a test frame, frames 1-8 train


def _kitti(tmp_path):
    src, splits = make_kitti(tmp_path)
    assert run("kitti", src, "--splits", splits, "--root", tmp_path / "data").exit_code == 0
    return tmp_path / "data" / "kitti"


def _frames(ds, vid):
    return sorted(int(ds.cols["frame"][r]) for r in ds.targets if ds.cols["video_id"][r] == vid)


def test_kitti_targets_next_to_a_test_frame_train_with_it_as_a_support(tmp_path):
    kitti = _kitti(tmp_path)
    ds = build_datasets(load_config("kbr"), [kitti])[0]
    assert _frames(ds, LEFT) == [1, 2, 3, 4, 6, 7, 8]  # 4 and 6 have the test frame 5 as a support
    row = next(r for r in ds.targets if ds.cols["video_id"][r] == LEFT and ds.cols["frame"][r] == 4)
    assert ds.neighbour(row[None], 1)[0] >= 0 and ds.cols["split"][ds.neighbour(row[None], 1)[0]] == "test"
    strict = build_datasets(load_config("kbr", ["data.test_supports=false"]), [kitti])[0]
    assert _frames(strict, LEFT) == [1, 2, 3, 7, 8]  # the stricter rule: no test image reaches the loss


def _mannequin_with_K_per_frame(tmp_path):
    """Clip a0's calibration covers frames 1-5 only (6 and 7 are train targets without K), its fx differs by frame."""
    src, splits = make_mannequin(tmp_path)
    calib = src / "train" / "a0" / "calibration.txt"
    lines = ["5 1"]
    for j in range(1, 6):
        lines += ["0 39 0 71", f"{60 + j} {61 + j} 36 20", "1 0 0", "0 1 0", "0 0 1", "0 0 0"]
    calib.write_text("\n".join(lines) + "\n")
    assert run("mannequin", src, "--splits", splits, "--root", tmp_path / "data").exit_code == 0
    return tmp_path / "data" / "mannequin"


def test_fixed_k_takes_the_first_frames_K_for_the_whole_clip(tmp_path):
    mc = _mannequin_with_K_per_frame(tmp_path)
    ds = build_datasets(load_config("fixed_k"), [mc])[0]
    rows = {int(ds.cols["frame"][r]): r for r in range(len(ds.key)) if ds.cols["video_id"][r] == "a0"}
    assert {6, 7} <= {int(ds.cols["frame"][r]) for r in ds.targets if ds.cols["video_id"][r] == "a0"}
    for frame in (1, 4, 8):
        K = ds.K_stored(rows[frame])
        assert (float(K[0, 0]), float(K[1, 1]), float(K[0, 2])) == pytest.approx((61, 62, 36))  # frame 1's
    per_frame = load_config("fixed_k", ["data.video_K=frame"])
    with pytest.raises(DataError, match="2 train frames have no fx"):
        build_datasets(per_frame, [mc])


def test_kbr_mixes_round_robin_in_the_authors_order_with_replacement(tmp_path):
    from kbr.train.loader import MixedBatchSampler, mix_order
    from kbr.train.show_batch import draw_samples
    from tests.helpers import make_dataset

    names = ["slowtv", "kitti_raw", "cribstv_mytours", "mannequin"]  # --data order, not the authors'
    assert mix_order(names, load_config("kbr").data.order) == [1, 3, 0, 2]  # K, M, S, then CribsTV (by prefix)
    s = MixedBatchSampler([100, 50, 60], [12, 4, 4], 2, seed=1, order=[1, 2, 0])
    assert [b[0][0] for b in s.batches()] == [1, 2, 0, 1, 2, 0, 0, 0, 0, 0]  # the longest alone at the end
    draws = [key[1] for b in MixedBatchSampler([50], [40], 40, seed=0).batches() for key in b]
    assert len(set(draws)) < 40  # drawn with replacement, as the authors' randomize
    ours = MixedBatchSampler([50], [40], 40, seed=0, mix="shuffle").batches()
    assert len({key[1] for b in ours for key in b}) == 40  # without replacement
    data = [make_dataset(tmp_path, n, size=(48, 64)) for n in ("slowtv", "kitti", "mannequin")]
    small = ["data.workers=0", "model.depth.pretrained=false", "model.pose.pretrained=false"]
    sets, items = draw_samples(load_config("kbr", small), data, n=16)  # the sampler fit and show-batch use
    assert [it["dataset"] for it in items[::4]] == [1, 2, 0, 1]  # kbr: KITTI, Mannequin, SlowTV, KITTI, ...
    assert load_config("kbr_pp").data.mix == "round_robin" and load_config("tiny").data.mix == "shuffle"
