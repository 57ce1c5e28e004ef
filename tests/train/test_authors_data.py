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
