import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from kbr.eval.render import to_csv, to_latex, to_markdown, write_table
from kbr.eval.table import build_table, load_results, mean_rank, relative_improvement


def kbr_cli(*args):
    from kbr.cli import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def write(folder, dataset, metrics, align="lsqr", name="m.json"):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(json.dumps({"dataset": dataset, "align": align, "metrics": metrics}))


@pytest.fixture()
def results(tmp_path):
    # model a: two seeds; b: one; c: one. kitti has point clouds, nyud does not.
    write(tmp_path / "a" / "s0", "kitti_eigen_benchmark", {"abs_rel": 10.0, "f_score_10": 20.0})
    write(tmp_path / "a" / "s1", "kitti_eigen_benchmark", {"abs_rel": 12.0, "f_score_10": 22.0})
    write(tmp_path / "a" / "s0", "nyud", {"abs_rel": 20.0, "delta_1.25": 70.0}, name="n.json")
    write(tmp_path / "b", "kitti_eigen_benchmark", {"abs_rel": 5.5, "f_score_10": 10.5})
    write(tmp_path / "b", "nyud", {"abs_rel": 10.0, "delta_1.25": 80.0}, name="n.json")
    write(tmp_path / "b", "nyud", {"abs_rel": 1.0, "delta_1.25": 99.0}, align="median", name="median.json")
    write(tmp_path / "c", "kitti_eigen_benchmark", {"abs_rel": 22.0, "f_score_10": 10.5})
    (tmp_path / "c" / "config.json").write_text(json.dumps({"lr": 1e-4}))  # not a metrics file
    return tmp_path


def test_columns_seeds_rank_improvement(results):
    sources = [str(results / m) for m in "abc"]
    table = build_table(load_results(sources), ref="a", models=["a", "b", "c"], protocol="corrected")
    assert table.columns == [("kitti_eigen_benchmark", "abs_rel"), ("kitti_eigen_benchmark", "f_score_10"),
                             ("nyud", "abs_rel"), ("nyud", "delta_1.25")]
    col = ("kitti_eigen_benchmark", "abs_rel")
    assert table.mean("a", col) == 11 and table.std("a", col) == pytest.approx(math.sqrt(2))
    assert math.isnan(table.std("b", col)) and table.n_seeds("a") == 2
    # ranks: kitti rel a=2 b=1 c=3; kitti F a=1, b/c tie 2.5; nyud rel a=2 b=1; nyud delta a=2 b=1
    assert mean_rank(table) == pytest.approx({"a": 7 / 4, "b": 5.5 / 4, "c": 5.5 / 2})
    imp = relative_improvement(table)
    assert imp["a"] == 0
    assert imp["b"] == pytest.approx(((11 - 5.5) / 11 + (10.5 - 21) / 21 + (20 - 10) / 20 + (80 - 70) / 70) * 25)
    assert imp["c"] == pytest.approx(((11 - 22) / 11 + (10.5 - 21) / 21) * 50)
    # kbr: the improvement column counts as one more ranked column (generate_tables.py): b 1, a 2, c 3
    kbr = build_table(load_results(sources), ref="a", models=["a", "b", "c"])
    assert kbr.protocol == "kbr" and kbr.rank == pytest.approx({"a": 9 / 5, "b": 6.5 / 5, "c": 8.5 / 3})


def test_writers(results, tmp_path):
    table = build_table(load_results([f"A={results / 'a'}", str(results / "b")]), ref="A")
    md = to_markdown(table)
    assert "| A * |" in md and "11.00 ± 1.41" in md and "**5.50**" in md and "δ<1.25" in md
    tex = to_latex(table)
    assert r"\multicolumn{2}{c}{kitti\_eigen\_benchmark}" in tex and r"11.00 $\pm$ 1.41" in tex
    csv_text = to_csv(table)
    assert csv_text.splitlines()[0].startswith("model,n_seeds,mean_rank,rel_improvement_pct,kitti")
    paths = write_table(table, tmp_path / "out")
    assert all(p.is_file() for p in paths.values()) and paths["png"].stat().st_size > 1000


def test_errors(results):
    with pytest.raises(ValueError, match="--ref"):
        build_table(load_results([str(results / "a")]), ref="zzz")
    with pytest.raises(ValueError, match="no metrics files"), pytest.warns(UserWarning, match="a: no median results; "
                                                                                            "found lsqr"):
        build_table(load_results([str(results / "a")], align="median"), ref="a")
    with pytest.raises(FileNotFoundError):
        load_results([str(results / "nope")])


ABLATION = Path(__file__).parent / "data" / "kbr_ablation_lsqr.json"
# A verbatim copy of one of the authors' published files: results/kbr/base/042/results/syns_test_last_lsqr.yaml
SYNS_TEST_BASE_042 = r"""Scale: 0.05901697157656144
Shift: 0.010898807269143617
AbsRel: 22.50625640315394
SqRel: 26.390186371860967
RMSE: 8.67049061739637
LogRMSE: 38.2780613240888
$\delta_{.05}$: 21.12885620635951
$\delta_{.1}$: 39.167806746791854
$\delta_{.25}$: 69.11232140787827
$\delta_{.25^2}$: 86.98506842125887
$\delta_{.25^3}$: 93.34424640874789
MAE: 4.7122886358153435
InvMAE: 1295.1011568738568
InvRMSE: 10088.88942082805
LogMAE: 23.42636755666425
LogSI: 37.55137075119024
Chamfer: 2.244868216860679
F-Score (5): 8.587039843724856
IoU (5): 4.625001608639527
F-Score (10): 18.524009113776348
IoU (10): 10.721963977809176
F-Score (20): 34.991846295004386
IoU (20): 22.757347098698084
Scale-Edges: 0.046956520432089546
Shift-Edges: 0.02103553849757851
AbsRel-Edges: 28.849165852864584
SqRel-Edges: 24.69405608781997
RMSE-Edges: 10.11944199187401
LogRMSE-Edges: 42.74839743134243
$\delta_{.05}$-Edges: 14.141606022936298
$\delta_{.1}$-Edges: 26.995829105983855
$\delta_{.25}$-Edges: 53.639596568354634
$\delta_{.25^2}$-Edges: 78.33144648971283
$\delta_{.25^3}$-Edges: 89.56365267100715
MAE-Edges: 6.4361907077381035
InvMAE-Edges: 631.1472492373067
InvRMSE-Edges: 5855.135509525795
LogMAE-Edges: 30.109416817060485
LogSI-Edges: 41.67721786851706
Chamfer-Edges: 4.249413269149517
F-Score (5)-Edges: 3.64906726314008
IoU (5)-Edges: 2.044564027049728
F-Score (10)-Edges: 8.375100462539445
IoU (10)-Edges: 4.91510677043011
F-Score (20)-Edges: 17.17993510673041
IoU (20)-Edges: 10.691757745006246
DirAcc-Edges: 70.59305210418015
Dir (-)-Edges: 3.9019842413501764
Dir (+)-Edges: 25.504963654469684
EdgeAcc-Edges: 3.4623186777633475
EdgeComp-Edges: 34.21804791240055
"""


@pytest.fixture()
def published(tmp_path):
    """The authors' results/kbr tree for the six KBR ablation models, 3 seeds, the nine headline datasets (the
    AbsRel and F-Score (10) or delta < 1.25 of each file, copied from jspenmar/slowtv_monodepth results/kbr)."""
    root = tmp_path / "results" / "kbr"
    for rel, metrics in json.loads(ABLATION.read_text()).items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{k}: {v!r}\n" for k, v in metrics.items()))
    (root / "base" / "042" / "results" / "syns_test_last_lsqr.yaml").write_text(SYNS_TEST_BASE_042)
    (root / "base" / "042" / "results" / "syns_test_best_lsqr.yaml").write_text("AbsRel: 1.0\n")  # not `last`
    (root / "base" / "042" / "results" / "nyud_last_median.yaml").write_text("AbsRel: 99.0\n")  # not lsqr
    return root


def test_published_results_map_onto_our_keys(published):
    import yaml

    from kbr.eval.published import published_metrics

    m = published_metrics(yaml.safe_load(SYNS_TEST_BASE_042))
    assert m["abs_rel"] == 22.50625640315394 and m["delta_1.25"] == 69.11232140787827
    assert m["f_score_10"] == 18.524009113776348 and m["chamfer"] == 2.244868216860679
    assert m["abs_rel_edges"] == 28.849165852864584 and m["f_score_10_edges"] == 8.375100462539445
    assert m["edge_acc"] == 3.4623186777633475 and m["edge_comp"] == 34.21804791240055
    assert m["dir_under"] == 3.9019842413501764 and "Scale" not in m and "iou_10" not in m
    assert published_metrics({"F-Score": 12.0, r"$\delta < 1.25$": 0.8})["delta_1.25"] == pytest.approx(80.0)
    records = load_results([f"base={published / 'base'}"])
    assert {r["dataset"] for r in records} == {"kitti_eigen_benchmark", "mannequin", "ddad", "diode_outdoor",
                                               "sintel", "syns_test", "diode_indoors", "nyud", "tum"}
    assert len(records) == 27 and all(r["protocol"] == "kbr" for r in records)  # best and median files skipped


def test_published_ablation_table_reproduces_the_paper(published, tmp_path):
    """The KBR ablation table (mean of seeds 42/195/335, lsqr, `last`), as generate_tables.py makes it."""
    code, out = kbr_cli("eval", "table", "--published", published, "--ref", "base", "--out", tmp_path / "t")
    assert code == 0, out
    md = (tmp_path / "t" / "table.md").read_text()
    rows = {line.split("|")[1].strip().rstrip(" *"): [c.strip().strip("*").split(" ±")[0]
                                                     for c in line.split("|")[2:-1]]
            for line in md.splitlines()[2:8]}
    # Rank (counting the MT% column, as the authors), MT% vs base, then AbsRel / F (or delta) per dataset:
    # KITTI Eigen-benchmark, Mannequin, DDAD, DIODE outdoor, Sintel, SYNS test, DIODE indoors, NYUD-v2, TUM
    paper = """
base         2.37 +0.00 6.84 56.17 14.39 17.67 12.63 20.21 33.49 57.08 33.34 40.81 22.40 18.50 14.91 80.77 11.59 87.23 15.02 80.86
fwd          2.79 -0.64 7.27 54.61 14.36 17.52 12.43 19.76 33.52 56.97 32.25 41.05 22.32 18.45 14.89 80.54 11.68 87.14 15.50 80.29
no_ar_aug    3.53 -3.86 8.32 50.15 14.32 17.87 14.75 16.90 34.49 55.82 33.25 40.51 23.38 17.33 14.58 81.69 11.24 87.77 14.61 81.76
no_learn_K   4.00 -2.76 7.09 55.19 14.95 17.11 14.30 18.15 33.49 57.10 33.39 41.43 22.56 18.67 15.41 79.98 12.06 86.14 15.75 80.07
no_rand_supp 3.16 -1.18 6.79 55.92 14.17 17.92 13.66 19.18 33.75 56.56 32.30 41.14 23.05 17.90 15.00 80.82 11.73 86.94 15.66 79.91
none         5.16 -7.59 8.66 48.33 14.62 17.01 18.46 15.17 34.38 55.62 31.88 40.27 23.32 17.97 15.15 80.30 11.88 86.35 15.55 79.81
"""  # noqa: E501
    paper = {line.split()[0]: " ".join(line.split()[1:]) for line in paper.strip().splitlines()}
    assert {m: " ".join(v) for m, v in rows.items()} == paper
    assert "Protocol: kbr" in md and "SYNS-Patches: the test split" in md and "6.84 ± 0.06" in md


def test_a_new_model_beside_the_published_baselines(published, tmp_path):
    mine = tmp_path / "mine"
    for ds, metrics in (("kitti_eigen_benchmark", {"abs_rel": 6.0, "f_score_10": 60.0}),
                        ("syns_val", {"abs_rel": 20.0, "f_score_10": 20.0})):
        (mine / "s0").mkdir(parents=True, exist_ok=True)
        (mine / "s0" / f"{ds}.json").write_text(json.dumps({"dataset": ds, "align": "lsqr", "protocol": "kbr",
                                                             "metrics": metrics}))
    code, out = kbr_cli("eval", "table", mine, "--published", published, "--ref", "base", "--datasets", "headline",
                        "--out", tmp_path / "t")
    assert code == 0, out
    md = (tmp_path / "t" / "table.md").read_text()
    assert md.splitlines()[2].startswith("| mine | ") and "syns_val" not in md  # only the nine headline sets
    assert "**6.00**" in md and "**60.00**" in md
    # results scored under another protocol are refused unless asked for
    (mine / "s0" / "kitti_eigen_benchmark.json").write_text(json.dumps(
        {"dataset": "kitti_eigen_benchmark", "align": "lsqr", "protocol": "corrected", "metrics": {"abs_rel": 6.0}}))
    code, out = kbr_cli("eval", "table", mine, "--published", published, "--ref", "base", "--out", tmp_path / "u")
    assert code == 2 and "different protocols (corrected, kbr) are not comparable" in out
    code, out = kbr_cli("eval", "table", "--published", mine, "--ref", "base", "--out", tmp_path / "v")
    assert code == 2 and "no model folders" in out
