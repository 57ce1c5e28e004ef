"""The authors' main table: KBR rows from `last`, baselines from `best`, the self-supervised baselines' KITTI rows
stereo-scaled; a cell from fewer seeds says so; missing results are named, never drawn as zero."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from kbr.eval.published import published_models
from kbr.eval.render import to_markdown, write_table
from kbr.eval.table import build_table, load_results
from tests.eval.test_table import ABLATION, kbr_cli, write

BASELINES = Path(__file__).parent / "data" / "kbr_baselines_042.json"


@pytest.fixture()
def authors(tmp_path):
    """results/{kbr,midas,benchmark}: the KBR base model (3 seeds, `last`), DPT-BEiT-L-512 and monodepth2-MS
    (seed 42, `best`; monodepth2's KITTI file is `stereo`), each file's AbsRel and F-Score / delta < 1.25 copied from
    jspenmar/slowtv_monodepth results/, with the legacy key names those baseline files use."""
    root = tmp_path / "results"
    files = {f"kbr/{k}": v for k, v in json.loads(ABLATION.read_text()).items() if k.startswith("base/")}
    files |= json.loads(BASELINES.read_text())
    for rel, metrics in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{k}: {v!r}\n" for k, v in metrics.items()))
    # files the table must not read: a median run, and a `last` baseline checkpoint
    (root / "midas" / "DPT_BEiT_L_512" / "042" / "results" / "nyud_best_median.yaml").write_text("AbsRel: 99.0\n")
    (root / "midas" / "DPT_BEiT_L_512" / "042" / "results" / "nyud_last_lsqr.yaml").write_text("AbsRel: 98.0\n")
    return root


def rows_of(md):
    return {line.split("|")[1].strip().rstrip(" *"): [c.strip().strip("*").split(" ±")[0]
                                                      for c in line.split("|")[2:-1]]
            for line in md.splitlines()[2:] if line.startswith("| ")}


def test_the_authors_main_table_picks_their_checkpoints(authors, tmp_path):
    code, out = kbr_cli("eval", "table", "--published", authors / "kbr", "--published", authors / "midas",
                        "--published", authors / "benchmark", "--ref", "base", "--out", tmp_path / "t")
    assert code == 0, out
    md = (tmp_path / "t" / "table.md").read_text()
    rows = rows_of(md)
    # the authors' published numbers (DPT-BEiT-L-512 is one run; its delta files hold fractions)
    assert rows["DPT_BEiT_L_512"][2:] == ("9.45 44.22 13.55 16.58 10.70 22.63 31.08 61.51 21.38 46.46 21.47 17.73 7.89 "
                                          "93.34 5.40 96.54 10.45 89.68").split()
    assert rows["monodepth2_MS"][2:4] == ["7.99", "49.23"]  # KITTI: the stereo-scaled file
    assert rows["base"][2:4] == ["6.84", "56.17"] and rows["base"][1] == "+0.00"
    assert "stereo alignment (the authors' table): monodepth2_MS on kitti_eigen_benchmark" in md
    # results/benchmark holds more models than the main table's four: --published-models main keeps its rows
    extra = authors / "benchmark" / "monodepth2_M" / "042" / "results" / "nyud_best_lsqr.yaml"
    extra.parent.mkdir(parents=True)
    extra.write_text("AbsRel: 30.0\n$\\delta < 1.25$: 0.5\n")
    args = ["eval", "table", "--published", authors / "kbr", "--published", authors / "midas", "--published",
            authors / "benchmark", "--ref", "base"]
    code, out = kbr_cli(*args, "--out", tmp_path / "all")
    assert code == 0 and "| monodepth2_M |" in (tmp_path / "all" / "table.md").read_text()
    code, out = kbr_cli(*args, "--published-models", "main", "--out", tmp_path / "main")
    assert code == 0 and rows_of((tmp_path / "main" / "table.md").read_text()) == rows
    # the improvement over base, as generate_tables.py computes it, from the same files
    records = load_results(published_models(authors / "kbr") + published_models(authors / "midas"))
    t = build_table(records, "base")
    imp = []
    for col in t.columns:
        x, r = t.mean("DPT_BEiT_L_512", col), t.mean("base", col)
        imp.append(100 * (x - r) / r * (1 if col[1] != "abs_rel" else -1))
    assert t.improvement["DPT_BEiT_L_512"] == pytest.approx(np.mean(imp))
    assert len(t.columns) == 18 and not math.isnan(t.rank["DPT_BEiT_L_512"])


def test_last_checkpoints_only_name_what_the_baselines_have(authors, tmp_path):
    code, out = kbr_cli("eval", "table", "--published", authors / "kbr", "--published", authors / "benchmark",
                        "--ref", "base", "--ckpt", "last", "--out", tmp_path / "t")
    assert code == 0, out
    assert "warning: monodepth2_MS: no lsqr results; found best lsqr, best stereo" in out
    code, out = kbr_cli("eval", "table", "--published", authors / "kbr", "--ref", "base", "--ckpt", "newest")
    assert code == 2 and "--ckpt 'newest'" in out


def test_a_model_scored_another_way_is_named(tmp_path):
    write(tmp_path / "kbr_model" / "s0", "nyud", {"abs_rel": 12.0, "delta_1.25": 85.0})
    write(tmp_path / "constant" / "s0", "nyud", {"abs_rel": 40.0, "delta_1.25": 30.0}, align="median")
    code, out = kbr_cli("eval", "table", tmp_path / "kbr_model", tmp_path / "constant", "--ref", "kbr_model",
                        "--out", tmp_path / "t")
    assert code == 0 and "warning: constant: no lsqr results; found median" in out
    md = (tmp_path / "t" / "table.md").read_text()
    assert "| constant | - | - | - | - |" in md  # a missing row is `-`, never 0 or nan
    # the chart leaves the missing bar out; table.png draws the table itself
    with pytest.warns(UserWarning, match="constant: no lsqr results"):
        records = load_results([str(tmp_path / "kbr_model"), str(tmp_path / "constant")])
    paths = write_table(build_table(records, "kbr_model"), tmp_path / "u")
    assert Image.open(paths["png"]).size[0] > 300 and paths["chart"].is_file()


def test_fewer_seeds_than_the_row_claims(tmp_path):
    for seed, (rel, d) in enumerate(((10.0, 80.0), (12.0, 82.0), (11.0, None))):
        write(tmp_path / "m" / f"s{seed}", "nyud", {"abs_rel": rel} | ({"delta_1.25": d} if d else {}))
    write(tmp_path / "m" / "s3", "tum", {"abs_rel": float("nan"), "delta_1.25": 70.0})  # a NaN is left out, named
    with pytest.warns(UserWarning, match=r"s3/m.json: abs_rel not a finite number"):
        records = load_results([str(tmp_path / "m")])
    md = to_markdown(build_table(records, "m"))
    assert "11.00 ± 1.00 |" in md and "81.00 ± 1.41 (2/3)" in md and "70.00 (1/3)" in md
    assert "(k/n): from k of the row's n seeds" in md
    write(tmp_path / "empty" / "s0", "nyud", {})
    with pytest.warns(UserWarning, match="no metrics"):
        assert load_results([str(tmp_path / "empty")]) == []


def test_a_reference_without_results_is_named(tmp_path):
    write(tmp_path / "a" / "s0", "nyud", {"abs_rel": 12.0, "delta_1.25": 85.0})
    write(tmp_path / "b" / "s0", "nyud", {"abs_rel": 40.0, "delta_1.25": 30.0}, align="median")
    code, out = kbr_cli("eval", "table", tmp_path / "a", tmp_path / "b", "--ref", "b", "--out", tmp_path / "t")
    assert code == 0 and "--ref b has no lsqr results" in out and "nan" not in out


def test_a_published_kitti_eigen_file_is_read_in_our_units(tmp_path):
    # cfg/eval/kitti_eigen.yaml scores the eigen set only: AbsRel a fraction, SqRel Eigen's, LogRMSE not x 100
    res = tmp_path / "results" / "kbr" / "base" / "042" / "results"
    res.mkdir(parents=True)
    (res / "kitti_eigen_last_lsqr.yaml").write_text("AbsRel: 0.105\nSqRel: 0.75\nRMSE: 4.5\nLogRMSE: 0.18\n")
    (res / "kitti_eigen_benchmark_last_lsqr.yaml").write_text("AbsRel: 6.84\nSqRel: 2.7\nMAE: 1.5\n")
    records = {r["dataset"]: r["metrics"] for r in load_results(published_models(tmp_path / "results" / "kbr"))}
    assert records["kitti_eigen"] == {"abs_rel": pytest.approx(10.5), "sq_rel_eigen": 0.75, "rmse": 4.5,
                                      "log_rmse": pytest.approx(18.0)}
    assert records["kitti_eigen_benchmark"] == {"abs_rel": 6.84, "sq_rel": 2.7, "mae": 1.5}


def write_published(root, models=("base", "fwd")):
    """The authors' KBR files of ``models`` (3 seeds, `last`, lsqr) copied to ``root/<model>``: a folder not named
    ``kbr``, as a user's copy of results/kbr/<model> is."""
    for rel, metrics in json.loads(ABLATION.read_text()).items():
        if rel.split("/")[0] in models:
            path = root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("".join(f"{k}: {v!r}\n" for k, v in metrics.items()))
    return root


def test_copied_model_folders_of_last_files_make_the_table(tmp_path):
    root = write_published(tmp_path / "copies")
    two = [f"A={root / 'base'}", f"B={root / 'fwd'}", "--ref", "A"]
    code, out = kbr_cli("eval", "table", *two, "--out", tmp_path / "t")
    assert code == 0, out
    assert "warning" not in out and "found last lsqr" not in out
    rows = rows_of((tmp_path / "t" / "table.md").read_text())
    assert rows["A"][2:4] == ["6.84", "56.17"] and rows["B"][1] == "-0.64"  # the paper's fwd improvement over base
    # a folder holding both checkpoints outside the authors' experiments: one line naming --ckpt, exit 2
    (root / "base" / "042" / "results" / "nyud_best_lsqr.yaml").write_text("AbsRel: 12.0\n")
    code, out = kbr_cli("eval", "table", *two, "--out", tmp_path / "u")
    assert code == 2 and len(out.strip().splitlines()) == 1, out
    assert out.startswith("error: A: ") and "both last and best" in out and "--ckpt last or --ckpt best" in out
    code, out = kbr_cli("eval", "table", *two, "--ckpt", "last", "--out", tmp_path / "v")
    assert code == 0 and rows_of((tmp_path / "v" / "table.md").read_text())["A"][2:4] == ["6.84", "56.17"]


def test_a_nan_in_a_published_file_is_skipped_as_pandas_does(tmp_path):
    root = write_published(tmp_path / "results" / "kbr", models=("base",))
    bad = root / "base" / "195" / "results" / "nyud_last_lsqr.yaml"
    bad.write_text("".join("AbsRel: .nan\n" if line.startswith("AbsRel") else line + "\n"
                           for line in bad.read_text().splitlines()))
    import yaml

    seeds = [yaml.safe_load((root / "base" / s / "results" / "nyud_last_lsqr.yaml").read_text())["AbsRel"]
             for s in ("042", "335")]
    with pytest.warns(UserWarning, match=r"195/results/nyud_last_lsqr.yaml: AbsRel is NaN: left out"):
        records = load_results(published_models(root))
    t = build_table(records, "base")
    assert t.mean("base", ("nyud", "abs_rel")) == pytest.approx(np.mean(seeds))  # the other seeds, not NaN
    assert len(t.values["base"][("nyud", "delta_1.25")]) == 3
    code, out = kbr_cli("eval", "table", "--published", root, "--ref", "base", "--out", tmp_path / "t")
    assert code == 0 and "nyud_last_lsqr.yaml: AbsRel is NaN" in out
    assert f"{np.mean(seeds):.2f} ± {np.std(seeds, ddof=1):.2f} (2/3)" in (tmp_path / "t" / "table.md").read_text()
