import json

import torch
from PIL import Image
from typer.testing import CliRunner

from kbr.train.araug import box_intrinsics
from kbr.train.cli import app
from kbr.train.geometry import flip_intrinsics
from tests.helpers import make_dataset

KEYS = {"video_id", "frame", "k", "src_hw", "crop_hw", "out_hw", "K", "augs"}


def test_show_batch_cli(mini, tmp_path):
    noK = make_dataset(tmp_path, "noK", K=False, videos=1)
    out = tmp_path / "show"
    r = CliRunner().invoke(app, ["show-batch", "--config", "tiny", "--data", str(mini), "--data", str(noK),
                                 "--set", "aug.araug=0.8", "--set", "data.batch_size=2", "--n", "12", "--seed", "4",
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    png = Image.open(out / "batch.png")
    assert png.width > 4 * 64 and png.height >= 12 * 160  # one row of four images per sample
    recs = json.loads((out / "batch.json").read_text())
    assert len(recs) == 12 and all(KEYS <= set(rec) for rec in recs)
    assert any(rec["K"] is None for rec in recs) and any(rec["K"] is not None for rec in recs)
    assert any(any(a.startswith("araug ") for a in rec["augs"]) for rec in recs)
    for rec in recs:
        assert rec["K"] is None or rec["dataset"] == "mini"
        H, W = rec["src_hw"]
        ch, cw = rec["crop_hw"]
        assert (H, W) == (48, 64) and ch <= H and cw <= W
        cropped = any(a.startswith("araug ") for a in rec["augs"])
        assert cropped == ((ch, cw) != (H, W))
        if rec["K"] is None:
            continue
        # K at out_hw is the index's K (fx = 0.8 W, c = W/2, H/2 at the stored size) through crop, resize, flip
        K = torch.tensor([[0.8 * W, 0, W / 2], [0, 0.8 * W, H / 2], [0, 0, 1]])
        K = box_intrinsics(K, rec["box"], rec["out_hw"])
        if "flip" in rec["augs"]:
            K = flip_intrinsics(K, rec["out_hw"][1])
        torch.testing.assert_close(torch.tensor(rec["K"]), K)
    again = tmp_path / "again"
    CliRunner().invoke(app, ["show-batch", "--config", "tiny", "--data", str(mini), "--data", str(noK), "--set",
                             "aug.araug=0.8", "--set", "data.batch_size=2", "--n", "12", "--seed", "4", "--out",
                             str(again)])
    assert json.loads((again / "batch.json").read_text()) == recs  # the seed decides the samples


def test_show_batch_bad_input(tmp_path):
    r = CliRunner().invoke(app, ["show-batch", "--data", str(tmp_path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "frames.parquet" in r.output
    r = CliRunner().invoke(app, ["show-batch", "--config", "nope", "--data", str(tmp_path), "--out", str(tmp_path)])
    assert r.exit_code == 2
