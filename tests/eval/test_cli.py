"""End to end on rendered frames with exact depth: convert-free targets -> predict -> score -> table."""

import json
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from kbr.cli import app
from kbr.eval.demo import noisy_prediction
from kbr.eval.predict import save_preds
from kbr.eval.targets import save_targets

runner = CliRunner()


def kbr(*args):
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


@pytest.fixture()
def targets(tmp_path, scene, scene_dir):
    _, depth, K = scene
    return save_targets(tmp_path / "targets" / "scene.npz", depth, K, images=scene_dir[1], cloud=True)


def test_predict_score_table_end_to_end(tmp_path, targets, tiny_model, scene):
    code, out = kbr("eval", "predict", tiny_model, targets, "--out", tmp_path / "preds" / "tiny.npz",
                    "--size", "32x64", "--viz", tmp_path / "viz")
    assert code == 0, out
    with np.load(tmp_path / "preds" / "tiny.npz") as z:
        assert z["pred"].shape == (4, 32, 64)
    assert len(list((tmp_path / "viz").glob("*.png"))) == 4

    code, out = kbr("eval", "score", tmp_path / "preds" / "tiny.npz", targets, "--out",
                    tmp_path / "results" / "tiny" / "scene.json", "--max-depth", 80)
    assert code == 0, out
    res = json.loads((tmp_path / "results" / "tiny" / "scene.json").read_text())
    assert res["n_scored"] == 4 and res["align"] == "lsqr" and "f_score_10" in res["metrics"]

    # a fixed synthetic prediction (two seeds) stands in for a second model
    for seed in (0, 1):
        save_preds(tmp_path / "preds" / f"syn{seed}.npz", noisy_prediction(scene[1], seed))
        code, out = kbr("eval", "score", tmp_path / "preds" / f"syn{seed}.npz", targets, "--out",
                        tmp_path / "results" / "synthetic" / f"seed{seed}" / "scene.json", "--max-depth", 80)
        assert code == 0, out
    code, out = kbr("eval", "table", tmp_path / "results" / "tiny", tmp_path / "results" / "synthetic",
                    "--ref", "tiny", "--out", tmp_path / "tables")
    assert code == 0, out
    md = (tmp_path / "tables" / "table.md").read_text()
    assert "| tiny * |" in md and "synthetic" in md and "±" in md
    assert all((tmp_path / "tables" / f"table.{ext}").is_file() for ext in ("md", "tex", "csv", "png"))
    # the near-exact synthetic prediction beats the untrained model
    syn = json.loads((tmp_path / "results" / "synthetic" / "seed0" / "scene.json").read_text())
    assert syn["metrics"]["abs_rel"] < res["metrics"]["abs_rel"]


def test_predict_on_a_folder(tmp_path, scene_dir, tiny_model):
    code, out = kbr("eval", "predict", tiny_model, scene_dir[0], "--out", tmp_path / "p.npz")
    assert code == 0, out
    with np.load(tmp_path / "p.npz") as z:
        assert z["pred"].shape == (4, 320, 640)  # default: 640 wide, aspect kept (48x96 -> 320x640)


def test_exact_prediction_scores_perfectly(tmp_path, targets, scene):
    save_preds(tmp_path / "p.npz", 2.0 / scene[1] + 0.3)
    code, out = kbr("eval", "score", tmp_path / "p.npz", targets, "--out", tmp_path / "m.json")
    assert code == 0, out
    res = json.loads((tmp_path / "m.json").read_text())
    m = res["metrics"]
    # kbr (the default): the authors' F = 2PR / (P + R + 1e-5), on every second point
    assert res["protocol"] == "kbr" and res["config"]["protocol"] == "kbr" and res["cloud_stride_used"] == 2
    assert m["abs_rel"] < 1e-3 and m["f_score_5"] == pytest.approx(100 * 2 / (2 + 1e-5), rel=1e-9)
    assert "[lsqr, kbr]" in out
    code, out = kbr("eval", "score", tmp_path / "p.npz", targets, "--out", tmp_path / "c.json", "--protocol",
                    "corrected")
    assert code == 0, out
    c = json.loads((tmp_path / "c.json").read_text())
    assert c["protocol"] == "corrected" and c["metrics"]["f_score_5"] == pytest.approx(100)


def test_cli_errors(tmp_path, targets):
    save_preds(tmp_path / "p.npz", np.ones((4, 8, 8)))
    code, out = kbr("eval", "score", tmp_path / "p.npz", targets, "--align", "mean", "--out", tmp_path / "m.json")
    assert code == 2 and "lsqr, median, none" in out
    code, out = kbr("eval", "score", tmp_path / "missing.npz", targets)
    assert code == 2 and "no such predictions file" in out
    code, out = kbr("eval", "predict", tmp_path / "p.npz", targets, "--size", "big")
    assert code == 2 and "HxW" in out
    code, out = kbr("eval", "convert", "sintel", tmp_path, "--out", tmp_path / "s.npz")
    assert code == 2 and "error: sintel: " in out and "skipped" not in out
    code, out = kbr("eval", "convert", "sintel", tmp_path, "--opt", "novalue")
    assert code == 2 and "KEY=VALUE" in out
    code, out = kbr("eval", "table", tmp_path, "--ref", "x", "--out", tmp_path / "t")
    assert code == 2 and "no metrics files" in out


def test_demo_runs(tmp_path):
    from kbr.eval.demo import run

    # a curated index whose val frames get predicted and visualised (they carry no depth)
    root = tmp_path / "data"
    (root / "demo" / "frames" / "v" / "0").mkdir(parents=True)
    Image.fromarray(np.zeros((24, 40, 3), np.uint8)).save(root / "demo" / "frames" / "v" / "0" / "000001.jpg")
    (root / "demo" / "index").mkdir()
    pq.write_table(pa.table({"path": ["demo/frames/v/0/000001.jpg"] * 2, "split": ["val", "train"]}),
                   root / "demo" / "index" / "frames.parquet")
    paths = run(tmp_path / "demo", n=3, hw=(48, 96), index=root / "demo" / "index" / "frames.parquet")
    assert "row_prior *" in paths["md"].read_text() and paths["png"].is_file()
    assert len(list((tmp_path / "demo" / "viz" / "held_out").glob("*.png"))) == 1


def test_score_shows_progress_and_states_the_stride(tmp_path, targets, scene):
    save_preds(tmp_path / "p.npz", 2.0 / scene[1] + 0.3)
    code, out = kbr("eval", "score", tmp_path / "p.npz", targets, "--out", tmp_path / "m.json")
    assert code == 0, out
    # stderr is not a terminal here: plain progress lines, the first with the estimated time left
    assert re.search(r"score: 1/4 images, [\d.]+ s elapsed, about [\d.]+ s left", out), out
    assert re.search(r"score: 4/4 images, [\d.]+ s elapsed\n", out), out
    res = json.loads((tmp_path / "m.json").read_text())
    assert res["cloud_stride_used"] == 2 and res["config"]["cloud_max_points"] == 2**21  # kbr: every 2nd point
    assert [it["cloud_stride"] for it in res["per_image"]] == [2] * 4

    code, out = kbr("eval", "score", tmp_path / "p.npz", targets, "--out", tmp_path / "capped.json",
                    "--cloud-max-points", 1000)
    assert code == 0, out
    assert "warning: 4 of 4 images have more than 1,000 valid pixels" in out
    capped = json.loads((tmp_path / "capped.json").read_text())
    assert capped["cloud_stride_used"] == 5 and capped["per_image"][0]["cloud_stride"] == 5  # ceil(48*96 / 1000)

    code, out = kbr("eval", "score", tmp_path / "p.npz", targets, "--out", tmp_path / "fast.json", "--no-chamfer")
    assert code == 0, out
    fast = json.loads((tmp_path / "fast.json").read_text())["metrics"]
    assert "chamfer" not in fast and fast == {k: v for k, v in res["metrics"].items() if k != "chamfer"}


def test_score_help_documents_the_point_cap():
    result = runner.invoke(app, ["eval", "score", "--help"], env={"COLUMNS": "240", "TERMINAL_WIDTH": "240"})
    assert result.exit_code == 0
    text = " ".join(result.output.replace("│", " ").split())
    assert "--cloud-max-points" in text and "max(S, ceil(N / cap))" in text and "0 = no cap" in text
    assert "--no-chamfer" in text


def test_score_takes_a_3x3_K_and_names_a_bad_one(tmp_path, scene):
    _, depth, K = scene
    save_preds(tmp_path / "p.npz", 2.0 / depth + 0.3)
    np.savez(tmp_path / "k33.npz", depth=depth, K=K[0, :3, :3])  # one 3x3 K for every image
    code, out = kbr("eval", "score", tmp_path / "p.npz", tmp_path / "k33.npz", "--out", tmp_path / "m.json",
                    "--protocol", "corrected")
    assert code == 0, out
    assert json.loads((tmp_path / "m.json").read_text())["metrics"]["f_score_5"] == pytest.approx(100)
    np.savez(tmp_path / "bad.npz", depth=depth, K=K[:, :2])
    code, out = kbr("eval", "score", tmp_path / "p.npz", tmp_path / "bad.npz", "--out", tmp_path / "bad.json")
    assert code == 2 and f"error: {tmp_path / 'bad.npz'}: field 'K' must be" in out and "(4, 2, 4)" in out
    assert not (tmp_path / "bad.json").exists()


def test_predict_help_and_device_default(tmp_path, targets, tiny_model):
    code, out = kbr("eval", "predict", "--help")
    text = " ".join(out.split())
    assert code == 0 and "kbr train" in text and "register_loader" not in text
    assert "[default: auto]" in text  # the same default as `kbr train fit`
    code, out = kbr("eval", "predict", tiny_model, targets, "--out", tmp_path / "p.npz", "--size", "32x64")
    assert code == 0, out  # auto: the CPU here
    code, out = kbr("eval", "predict", tiny_model, targets, "--out", tmp_path / "p2.npz", "--device", "tpu")
    assert code == 2 and out.strip().splitlines() == ["error: --device 'tpu': choose auto, cpu or cuda[:N]"]


def test_protocol_is_recorded_and_must_match(tmp_path, scene):
    _, depth, K = scene
    save_preds(tmp_path / "p.npz", 2.0 / depth + 0.3)
    save_targets(tmp_path / "kbr.npz", depth, K, protocol="kbr")
    code, out = kbr("eval", "score", tmp_path / "p.npz", tmp_path / "kbr.npz", "--out", tmp_path / "m.json",
                    "--protocol", "corrected")
    assert code == 2 and len(out.strip().splitlines()) == 1
    assert "converted with --protocol kbr, scored with --protocol corrected" in out
    code, out = kbr("eval", "score", tmp_path / "p.npz", tmp_path / "kbr.npz", "--protocol", "paper")
    assert code == 2 and "--protocol 'paper': choose kbr or corrected" in out
    code, out = kbr("eval", "convert", "tum", tmp_path, "--protocol", "paper")
    assert code == 2 and "choose kbr or corrected" in out


def test_nyud_crop_follows_the_protocol(tmp_path):
    depth = np.full((2, 480, 640), 3.0, np.float32)
    save_preds(tmp_path / "p.npz", 1 / depth)
    save_targets(tmp_path / "nyud.npz", depth, np.eye(3), dataset="nyud")
    n = {}
    for protocol in ("kbr", "corrected"):
        code, out = kbr("eval", "score", tmp_path / "p.npz", tmp_path / "nyud.npz", "--force", "--out",
                        tmp_path / "m.json", "--protocol", protocol)
        assert code == 0, out
        res = json.loads((tmp_path / "m.json").read_text())
        n[protocol] = (res["config"]["crop"], res["per_image"][0]["n_pixels"])
    # the authors' evaluator swaps its crop flags: NYUD gets the Eigen crop; corrected: the NYUD border crop
    assert n["kbr"] == ("eigen", (int(0.99189189 * 480) - int(0.40810811 * 480)) * (616 - 23))
    assert n["corrected"] == ("nyud", (471 - 45) * (601 - 41))


def test_syns_edge_metrics(tmp_path):
    from kbr.eval.edges import canny

    h, w = 96, 128
    depth = np.full((2, h, w), 20.0, np.float32)
    depth[:, 30:70, 40:90] = 5.0  # a near box in front of a far wall: depth edges around it
    depth[1, 30:70, 40:90] += np.linspace(0, 2, 50, dtype=np.float32)
    edge = np.stack([canny(np.log(d)) for d in depth])  # the target's depth boundaries
    K = np.stack([np.array([[100.0, 0, w / 2], [0, 100, h / 2], [0, 0, 1]])] * 2)
    save_targets(tmp_path / "syns.npz", depth, K, edge=edge, dataset="syns_val")
    blur = np.stack([np.asarray(Image.fromarray(1 / d).resize((w // 4, h // 4), Image.Resampling.BILINEAR))
                     for d in depth])
    save_preds(tmp_path / "exact.npz", 1 / depth)
    save_preds(tmp_path / "blur.npz", blur)
    res = {}
    for name in ("exact", "blur"):
        for protocol in ("kbr", "corrected"):
            code, out = kbr("eval", "score", tmp_path / f"{name}.npz", tmp_path / "syns.npz", "--force", "--out",
                            tmp_path / "m.json", "--protocol", protocol)
            assert code == 0, out
            res[name, protocol] = json.loads((tmp_path / "m.json").read_text())
    exact = res["exact", "kbr"]["metrics"]
    assert exact["edge_acc"] == 0 and exact["edge_comp"] == 0 and exact["abs_rel_edges"] < 1e-3
    assert res["exact", "kbr"]["units"]["edge_acc"] == "px" and "f_score_10_edges" in exact
    blurred = res["blur", "kbr"]
    assert 0 < blurred["metrics"]["edge_acc"] < 10 and blurred["metrics"]["edge_comp"] > 0
    # kbr refits the alignment on the edge pixels (a second evaluator pass); corrected keeps the image's
    kbr_item, fixed_item = blurred["per_image"][0], res["blur", "corrected"]["per_image"][0]
    assert kbr_item["edge_scale"] != pytest.approx(kbr_item["scale"], rel=1e-3)
    assert fixed_item["edge_scale"] == fixed_item["scale"]
    # kbr counts the directional accuracy over every pixel, corrected over the valid ones (all valid here)
    assert res["exact", "kbr"]["metrics"]["dir_acc"] == res["exact", "corrected"]["metrics"]["dir_acc"] == 100


def test_eval_never_replaces_a_file_without_force(tmp_path, scene, targets, tiny_model):
    """predict, score and convert refuse an --out that exists (a user's metrics.json, a manifest, a split list)
    in one line, before any work, and leave it as it was; --force replaces it; a folder is refused either way."""
    _, depth, K = scene
    save_preds(tmp_path / "p.npz", 2.0 / depth + 0.3)
    save_targets(tmp_path / "t.npz", depth, K, dataset="mine")
    mine = tmp_path / "mine.txt"
    for cmd in (["eval", "score", tmp_path / "p.npz", tmp_path / "t.npz"], ["eval", "predict", tiny_model, targets],
                ["eval", "convert", "rgbd", tmp_path / "nowhere"]):
        mine.write_text("the user's own file\n")
        code, out = kbr(*cmd, "--out", mine)
        assert code == 2 and out.strip().splitlines() == [
            f"error: --out {mine} exists: nothing was written (--force replaces it)"], (cmd, out)
        assert mine.read_text() == "the user's own file\n"
        code, out = kbr(*cmd, "--out", tmp_path, "--force")
        assert code == 2 and "a folder; --out names the file to write" in out, (cmd, out)
    code, out = kbr("eval", "score", tmp_path / "p.npz", tmp_path / "t.npz", "--out", mine, "--force")
    assert code == 0, out
    assert json.loads(mine.read_text())["dataset"] == "mine"


def _another_model(tiny_model, path):
    """The tiny model with another bias: another checkpoint (another sha256) that predicts as well."""
    import warnings

    import torch

    with warnings.catch_warnings():  # (TorchScript is deprecated in recent torch, as in conftest's tiny_model)
        warnings.simplefilter("ignore", FutureWarning)
        m = torch.jit.load(str(tiny_model))
        with torch.no_grad():
            m.conv.bias.fill_(0.3)
        torch.jit.save(m, str(path))
    return path


def test_suite_never_mixes_two_models_in_one_results_folder(tmp_path, tiny_model, scene, scene_dir):
    """A results folder is one model's column in `kbr eval table`. A second model's suite into it, or the same
    model at another alignment, would replace results (and, for a dataset it skips, leave the first model's beside
    its own): refused before any work unless --force, which leaves only the new model's results."""
    from kbr.train.models.weights import sha256

    _, depth, K = scene
    for name in ("a", "b"):
        save_targets(tmp_path / "t" / f"{name}.npz", depth, K, images=scene_dir[1], cloud=False)
    res = tmp_path / "res"
    for _ in range(2):  # the same model twice: a refresh, not a mix
        code, out = kbr("eval", "suite", tiny_model, tmp_path / "t", "--out", res)
        assert code == 0, out
    (res / "preds" / "a.npz.tmp.npz").write_bytes(b"PK\x03\x04cut")  # a killed predict's temporary: not a result
    code, out = kbr("eval", "suite", tiny_model, tmp_path / "t", "--out", res)
    assert code == 0, out
    (res / "preds" / "z.npz").write_bytes(b"")  # which model made it is unknown: refused, never a traceback
    code, out = kbr("eval", "suite", tiny_model, tmp_path / "t", "--out", res)
    assert code == 2 and "Traceback" not in out, out
    assert f"error: --out {res} holds predictions of another checkpoint (preds/z.npz: no checkpoint named" in out
    before = {p: p.read_bytes() for p in res.rglob("*") if p.is_file()}
    other = _another_model(tiny_model, tmp_path / "other.pt")
    code, out = kbr("eval", "suite", other, tmp_path / "t", "--out", res)
    assert code == 2 and "Traceback" not in out, out
    assert f"error: --out {res} holds results of another checkpoint (a.json: sha256 {sha256(tiny_model)[:12]}" in out
    assert "nothing was written (--force replaces them, or choose another --out)" in out
    code, out = kbr("eval", "suite", tiny_model, tmp_path / "t", "--out", res, "--align", "median")
    assert code == 2 and f"error: --out {res} holds a.json scored with --align lsqr" in out, out
    assert {p: p.read_bytes() for p in res.rglob("*") if p.is_file()} == before

    save_targets(tmp_path / "none" / "a.npz", depth, K, cloud=False)  # no images: nothing can be scored
    code, out = kbr("eval", "suite", other, tmp_path / "none", "--out", res, "--force")
    assert code == 2 and "no dataset could be scored" in out, out
    assert {p: p.read_bytes() for p in res.rglob("*") if p.is_file()} == before  # --force lost nothing then

    (tmp_path / "t" / "b.npz").unlink()  # b is not scored this time: the first model's b must not stay beside
    code, out = kbr("eval", "suite", other, tmp_path / "t", "--out", res, "--force")
    assert code == 0 and "--force: deleted 3 result file(s) of another checkpoint" in out, out
    assert sorted(p.relative_to(res).as_posix() for p in res.rglob("*") if p.is_file()) == ["a.json", "preds/a.npz"]
    assert json.loads((res / "a.json").read_text())["ckpt_sha256"] == sha256(other)


def test_table_refuses_a_results_folder_of_two_checkpoints(tmp_path, tiny_model, scene, scene_dir):
    """Results copied together by hand: one table column would be two models. The table names the folder and
    both checkpoints instead (exit 2, nothing written)."""
    _, depth, K = scene
    for name in ("a", "b"):
        save_targets(tmp_path / "t" / f"{name}.npz", depth, K, images=scene_dir[1], cloud=False)
    other = _another_model(tiny_model, tmp_path / "other.pt")
    for model, folder in ((tiny_model, "one"), (other, "two")):
        code, out = kbr("eval", "suite", model, tmp_path / "t", "--out", tmp_path / "res" / folder)
        assert code == 0, out
    code, out = kbr("eval", "table", tmp_path / "res" / "one", tmp_path / "res" / "two", "--ref", "one",
                    "--out", tmp_path / "tab")
    assert code == 0, out  # one model per folder: a table
    (tmp_path / "res" / "two" / "b.json").replace(tmp_path / "res" / "one" / "b.json")
    code, out = kbr("eval", "table", tmp_path / "res" / "one", tmp_path / "res" / "two", "--ref", "one",
                    "--out", tmp_path / "t2")
    assert code == 2 and "Traceback" not in out, out
    assert f"error: {tmp_path / 'res' / 'one'}: results of 2 checkpoints (a.json: sha256 " in out, out
    assert not (tmp_path / "t2").exists()
    for model, seed in ((tiny_model, "s0"), (other, "s1")):  # seeds: a folder each below the model's, averaged
        code, out = kbr("eval", "suite", model, tmp_path / "t", "--out", tmp_path / "seeds" / "m" / seed)
        assert code == 0, out
    code, out = kbr("eval", "table", tmp_path / "seeds" / "m", "--ref", "m", "--out", tmp_path / "t3")
    assert code == 0 and "| m * |" in out, out
