import json

import numpy as np
import pyarrow as pa
import pytest
import torch
from PIL import Image

from kbr.train.araug import fit_pixels
from kbr.train.augment import AugConfig
from kbr.train.config import load_config
from kbr.train.data import DataError, DatasetSpec, SupportDataset, load_image
from kbr.train.loader import MixedBatchSampler, MixedDataset, build_datasets, build_loader, collate, dataset_specs
from kbr.train.trainer import fit
from tests.helpers import make_dataset, tiny_cfg


def _ds(path, **kw):
    return SupportDataset(DatasetSpec(path, size=kw.pop("size", (48, 64))), aug=kw.pop("aug", AugConfig.off()), **kw)


def test_item_shapes_and_K_rescaled(mini):
    ds = _ds(mini, size=(24, 32))
    it = ds[(0, 1)]
    assert it["imgs"].shape == (3, 3, 24, 32) and it["aug"].shape == (3, 3, 24, 32)
    # stored 64x48 with fx = 0.8 * 64, cx = 32: halved with half-pixel centres
    torch.testing.assert_close(it["K"], torch.tensor([[25.6, 0, 15.75], [0, 25.6, 11.75], [0, 0, 1]]))
    assert it["has_K"]


def test_supports_are_same_segment_at_plus_minus_k(mini):
    ds = _ds(mini)
    c = ds.cols
    for seed in range(40):
        rng = np.random.default_rng(seed)
        row, k, _ = ds.resolve(seed % len(ds), rng)
        assert 1 <= k <= 5 and c["split"][row] == "train"
        for off in (-k, k):
            j = ds.neighbour(np.array([row]), off)[0]
            assert j >= 0 and c["video_id"][j] == c["video_id"][row] and c["segment"][j] == c["segment"][row]
            assert c["frame"][j] == c["frame"][row] + off and c["split"][j] != "val"


def test_k_ranges_by_category(tmp_path):
    drive = _ds(make_dataset(tmp_path, "drv", category="driving", videos=1))
    cribs = _ds(make_dataset(tmp_path, "cribstv_x", category="indoor", videos=1))
    hand = _ds(make_dataset(tmp_path, "hand", category="underwater", videos=1, per_segment=30))
    ks = lambda d: {d.resolve(i % len(d), np.random.default_rng(i))[1] for i in range(200)}  # noqa: E731
    assert ks(drive) == {1}
    assert ks(cribs) <= {1, 2, 3} and 3 in ks(cribs)
    assert ks(hand) == {1, 2, 3, 4, 5}


def test_fixed_supp(mini):
    ds = _ds(mini, fixed_supp=True)
    assert {ds.resolve(i % len(ds), np.random.default_rng(i))[1] for i in range(50)} == {1}


def test_missing_supports_bounded_retries(tmp_path):
    # Every third frame missing: many (target, k) draws fail; the dataset must redraw, never loop or crash.
    ds = _ds(make_dataset(tmp_path, "holes", videos=1, segments=1, per_segment=30, missing=(2, 5, 8, 11, 14, 17)),
             max_retries=3)
    for i in range(100):
        row, k, tries = ds.resolve(i % len(ds), np.random.default_rng(i))
        assert tries <= 3 and ds._ok(np.array([row]), k)[0]
        ds[(i % len(ds), i)]


def test_no_usable_targets_and_require_K(tmp_path):
    with pytest.raises(DataError, match="support"):
        _ds(make_dataset(tmp_path, "lonely", videos=1, segments=1, per_segment=3, val_last=0, gap=0,
                         missing=(1,)))
    with pytest.raises(DataError, match="intrinsics"):
        _ds(make_dataset(tmp_path, "nok", K=False), require_K=True)
    with pytest.raises(DataError, match="frames index"):
        _ds(tmp_path / "absent")


def test_val_split_targets(mini):
    ds = _ds(mini, split="val")
    assert set(ds.cols["split"][ds.targets]) == {"val"}


def test_sampler_mixing_redraw_and_shards():
    s = MixedBatchSampler([100, 10], [12, 6], batch_size=3, seed=1)
    b0 = s.batches()
    assert len(b0) == len(s) == 6
    assert all(len({d for d, *_ in b}) == 1 for b in b0)  # each batch from one dataset
    assert all(len({key[3] for key in b}) == 1 for b in b0)  # one batch seed (one AR-Aug plan) per batch
    assert sum(b[0][0] == 1 for b in b0) == 2
    s.set_epoch(1)
    assert s.batches() != b0  # redrawn every epoch
    s.set_epoch(0, start=2)
    assert list(s) == b0[2:]
    shards = [MixedBatchSampler([100, 10], [12, 6], 3, 1, r, 2).batches() for r in range(2)]
    assert len(shards[0]) == len(shards[1]) == 3
    assert not {str(b) for b in shards[0]} & {str(b) for b in shards[1]}
    with pytest.raises(ValueError):
        MixedBatchSampler([1], [1, 2], 1)


def test_loader_batches_and_determinism(mini, tmp_path):
    other = make_dataset(tmp_path, "other", category="driving", size=(80, 40))
    sets = [_ds(mini, aug=AugConfig()), _ds(other, aug=AugConfig())]
    loader = build_loader(sets, [4, 4], 2, 0)
    batches = list(loader)
    assert len(batches) == 4
    for b in batches:
        B, N, C, H, W = b["imgs"].shape
        assert (B, N, C) == (2, 3, 3) and b["aug"].shape == b["imgs"].shape and b["K"].shape == (2, 3, 3)
    again = list(build_loader(sets, [4, 4], 2, 0))
    assert all(torch.equal(a["aug"], b["aug"]) for a, b in zip(batches, again))


def test_collate_flip_updates_K(mini):
    ds = _ds(mini, aug=AugConfig(flip=1.0, jitter=0, randaug=0, cutout=0, araug=0))
    plain = _ds(mini)
    a, b = ds[(0, 5)], plain[(0, 5)]
    assert torch.equal(a["imgs"], b["imgs"].flip(-1))
    torch.testing.assert_close(a["K"][0, 2], 63 - b["K"][0, 2])
    batch = collate([MixedDataset([ds])[(0, 0, 5)]])
    assert batch["imgs"].shape == (1, 3, 3, 48, 64) and batch["meta"][0]["augs"] == ["flip"]


# -- AR-Aug on the stored frames ------------------------------------------------------------------------------

KST = (500.0, 500.0, 639.5, 359.5)  # fx, fy, cx, cy of the 720x1280 JPEG fixture
DOT = (652.0, 345.0)  # where the fixture's bright disc is, in stored pixels (near the centre: in every crop)


def _jpeg_dataset(root, name, hw=(720, 1280), frames=8, videos=1):
    """A dataset of JPEG frames, a bright disc at ``DOT`` on grey, K = ``KST`` in the index."""
    from kbr.curate.index import FRAMES, write_table

    H, W = hw
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.full((H, W, 3), 30, np.uint8)
    img[(xx - DOT[0]) ** 2 + (yy - DOT[1]) ** 2 <= 9.5 ** 2] = 230
    rows = []
    for v in range(videos):
        for f in range(frames):
            rel = f"{name}/frames/v{v}/0000/{f:07d}.jpg"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(root / rel, quality=95)
            rows.append({"dataset": name, "video_id": f"v{v}", "category": "natural", "subcategory": "",
                         "segment": 0, "frame": f, "time_s": f / 10, "path": rel, "width": W, "height": H,
                         "split": "train", "fx": KST[0], "fy": KST[1], "cx": KST[2], "cy": KST[3]})
    write_table(pa.Table.from_pylist(rows, schema=FRAMES), root / name / "index" / "frames.parquet")
    return root / name


@pytest.fixture(scope="module")
def jpegs(tmp_path_factory):
    return _jpeg_dataset(tmp_path_factory.mktemp("jpeg"), "slowtv_jpeg")


def _centroid(img: torch.Tensor, near: torch.Tensor, r: float = 14) -> torch.Tensor:
    g = img.mean(0)
    ys, xs = torch.meshgrid(torch.arange(g.shape[0]).float(), torch.arange(g.shape[1]).float(), indexing="ij")
    w = (g - g.median()).clamp(min=0) * (((xs - near[0]).abs() < r) & ((ys - near[1]).abs() < r))
    return torch.stack([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


@pytest.mark.parametrize("draft", [True, False])
def test_araug_K_consistency_on_stored_frames(jpegs, draft):
    """A 3-D point seen at the disc projects, through each sample's K, onto the disc in the network's image."""
    X = torch.tensor([(DOT[0] - KST[2]) / KST[0] * 4, (DOT[1] - KST[3]) / KST[1] * 4, 4.0])
    aug = AugConfig(araug=0.8, flip=0.5, jitter=0, randaug=0, cutout=0)
    ds = SupportDataset(DatasetSpec(jpegs, size=(192, 320), draft=draft), aug=aug)
    seen = set()
    for i in range(40):
        it = ds[(i % len(ds), i, 1000 + i)]
        flipped = "flip" in it["meta"]["augs"]
        seen |= {flipped, it["meta"]["ratio"] is None}
        Xi = X * torch.tensor([-1.0, 1, 1]) if flipped else X  # a flip mirrors the scene
        u = (it["K"] @ Xi)[:2] / Xi[2]
        assert (_centroid(it["imgs"][0], u) - u).abs().max() < 0.1, it["meta"]
    assert seen == {True, False}  # flipped and not, cropped and not


def test_draft_decodes_smaller_same_geometry(jpegs):
    path = next((jpegs / "frames").rglob("*.jpg"))
    box = (100.5, 301.0, 480, 640)
    a, hw = load_image(path, (96, 128), box, draft=True, expect_hw=(720, 1280))
    b, _ = load_image(path, (96, 128), box, draft=False)
    assert hw == (720, 1280) and a.shape == b.shape == (3, 96, 128)
    assert not torch.equal(a, b) and (a - b).abs().mean() < 0.01  # another decode, the same picture
    with pytest.raises(DataError, match="index says"):
        load_image(path, (96, 128), expect_hw=(376, 1242))


def test_loader_sizes_from_stored_frames(jpegs):
    aug = AugConfig(araug=0.7, araug_ref=(384, 640), jitter=0, randaug=0, cutout=0)
    ds = SupportDataset(DatasetSpec(jpegs, size=(384, 640)), aug=aug)
    ratios = set()
    for b in build_loader([ds], [48], 4, 0, seed=3):
        h, w = b["imgs"].shape[-2:]
        assert b["aug"].shape == b["imgs"].shape and len({m["ratio"] for m in b["meta"]}) == 1
        for m in b["meta"]:
            ratios.add(m["ratio"])
            assert m["src_hw"] == [720, 1280] and m["out_hw"] == [h, w]
            ch, cw = m["crop_hw"]
            if m["ratio"] is None:  # uncropped: the stored frame fitted into the reference's pixels
                assert (ch, cw, h, w) == (720, 1280, 352, 640)
            else:  # a crop of the stored frame, resized once to at most 0.8 x the reference's pixels
                assert ch <= 720 and cw <= 1280 and (360 <= ch < 720 or 640 <= cw < 1280)
                assert h % 32 == 0 and w % 32 == 0 and h * w <= 0.8 * 384 * 640
                assert (h, w) == fit_pixels((ch, cw), (384, 640), 0.8)
    assert None in ratios and len(ratios) > 3


def test_per_dataset_sizes(tmp_path):
    kitti = make_dataset(tmp_path, "kitti_raw", size=(1242, 376), videos=1, segments=1, per_segment=8, val_last=3)
    stv = make_dataset(tmp_path, "slowtv", size=(128, 72), videos=1, segments=1, per_segment=8, val_last=3)
    cfg = load_config("kbr", ["model.depth.pretrained=false", "model.pose.pretrained=false"])
    assert [s.size for s in dataset_specs(cfg, [kitti, stv])] == [(192, 640), (384, 640)]  # data.sizes by prefix
    val = build_datasets(cfg, [kitti, stv], "val")
    assert [tuple(d[(0, 0)]["imgs"].shape[-2:]) for d in val] == [(192, 640), (384, 640)]
    train = build_datasets(cfg, [kitti], "train")[0]
    never = train.aug.model_copy(update=dict(araug=1e-12))
    train.aug = never  # authors' rule for uncropped batches: KITTI's stored 376x1242 fitted into 384x640 pixels
    assert tuple(train[(0, 0, 0)]["imgs"].shape[-2:]) == (256, 864)
    train.aug = never.model_copy(update=dict(araug_skip="size"))  # or the network size
    assert tuple(train[(0, 0, 0)]["imgs"].shape[-2:]) == (192, 640)


# -- validation sample ----------------------------------------------------------------------------------------


def test_val_spread_covers_every_video(tmp_path):
    ds = _ds(make_dataset(tmp_path, "many", videos=5, segments=2, per_segment=12, val_last=6), split="val")
    vids = lambda idx: set(ds.cols["video_id"][ds.targets[idx]])  # noqa: E731
    a = ds.spread(10, seed=0)
    assert len(a) == len(set(a)) == 10 and vids(a) == set(ds.cols["video_id"])
    assert np.array_equal(a, ds.spread(10, seed=0)) and not np.array_equal(a, ds.spread(10, seed=1))
    assert np.array_equal(ds.spread(10 ** 6), np.arange(len(ds)))
    first = np.arange(10)  # what validation used to take: the first sorted frames, one video
    assert len(vids(first)) < 5


def test_val_loss_per_dataset_logged(mini, tmp_path):
    other = make_dataset(tmp_path, "other", videos=3, val_last=4)
    out = tmp_path / "run"
    # two samples of each an epoch, batch 2: step 2 ends the first epoch, a validation point of the schedule
    fit(tiny_cfg(**{"data.n_per_epoch": "{default: 2}"}), [mini, other], out, device="cpu", max_steps=2,
        progress=False)
    recs = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    val = [r for r in recs if "val_loss" in r][-1]
    assert {"val_loss/mini", "val_loss/other"} <= set(val)
    assert val["val_loss"] == pytest.approx((val["val_loss/mini"] + val["val_loss/other"]) / 2)
