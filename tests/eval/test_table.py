import json
import math

import pytest

from eval.table import (
    build_table,
    load_results,
    mean_rank,
    relative_improvement,
    to_csv,
    to_latex,
    to_markdown,
    write_table,
)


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
    table = build_table(load_results(sources), ref="a", models=["a", "b", "c"])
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
    with pytest.raises(ValueError, match="no metrics files"):
        build_table(load_results([str(results / "a")], align="median"), ref="a")
    with pytest.raises(FileNotFoundError):
        load_results([str(results / "nope")])
