"""The authors' published results: their file layout, names, units, and which checkpoint and rows their tables use.

jspenmar/slowtv_monodepth publishes per-seed results as ``results/<experiment>/<model>/<seed>/results/
<dataset>_<ckpt>_<align>.yaml``, with keys such as ``AbsRel``, ``F-Score (10)`` and the LaTeX-named delta < 1.25.
``PUBLISHED_DATASETS`` maps their dataset names (``mc``, ``syns_test``, ...) to ours and ``PUBLISHED_METRICS`` their
metric names to our keys. ``published_ckpt`` and ``MAIN_TABLE_MODELS`` are their ``api/eval/generate_tables.py``
``main``'s choices: ``last`` for the KBR models, ``best`` for the baselines (a folder holding one checkpoint's
files alone gets that one), and the rows of the main table.
``eval.table.load_results`` reads these files beside our metrics JSONs.
"""

from __future__ import annotations

import re
from pathlib import Path

# The authors' dataset names (their cfg/eval/*.yaml and results file names) -> ours.
PUBLISHED_DATASETS = {"kitti_eigen_benchmark": "kitti_eigen_benchmark", "mc": "mannequin", "ddad": "ddad",
                      "diode_outdoor": "diode_outdoor", "diode_indoors": "diode_indoors", "sintel": "sintel",
                      "syns_test": "syns_test", "syns_val": "syns_val", "nyud": "nyud", "tum": "tum",
                      "kitti_eigen_zhou": "kitti_eigen_zhou", "kitti_eigen": "kitti_eigen"}
# Their metric names (src/core/metrics.py; the benchmark set overwrites the Eigen AbsRel/SqRel/LogRMSE) -> ours.
PUBLISHED_METRICS = {"AbsRel": "abs_rel", "SqRel": "sq_rel", "RMSE": "rmse", "LogRMSE": "log_rmse", "MAE": "mae",
                     "InvRMSE": "inv_rmse", "LogSI": "log_si", r"$\delta_{.25}$": "delta_1.25",
                     r"$\delta_{.25^2}$": "delta_1.25^2", r"$\delta_{.25^3}$": "delta_1.25^3",
                     "F-Score (5)": "f_score_5", "F-Score (10)": "f_score_10", "F-Score (20)": "f_score_20",
                     "Chamfer": "chamfer", "EdgeAcc": "edge_acc", "EdgeComp": "edge_comp", "DirAcc": "dir_acc",
                     "Dir (-)": "dir_under", "Dir (+)": "dir_over", "SqRelEigen": "sq_rel_eigen"}
EDGE_ONLY = {"edge_acc", "edge_comp", "dir_acc", "dir_under", "dir_over"}  # computed in the edge pass only
# Legacy names of some external baselines' files, merged as generate_tables.py ``filter_df`` does.
LEGACY_METRICS = {"F-Score": ("f_score_10", 1.0), r"$\delta < 1.25$": ("delta_1.25", 100.0)}
PUBLISHED_FILE = re.compile(r"^(?P<dataset>.+)_(?P<ckpt>last|best)_(?P<align>[^_]+)\.yaml$")



def published_metrics(data: dict) -> dict[str, float]:
    """Our metric keys from one of the authors' results YAMLs (unknown keys are dropped).

    ``X-Edges`` becomes ``x_edges``, except the edge metrics themselves (``EdgeAcc-Edges`` -> ``edge_acc``); the
    legacy ``F-Score`` and the LaTeX ``delta < 1.25`` (a fraction) fill ``f_score_10`` and ``delta_1.25`` when those are
    missing.
    """
    out = {}
    for key, value in data.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            continue
        base, edges = (key[:-len("-Edges")], True) if key.endswith("-Edges") else (key, False)
        ours = PUBLISHED_METRICS.get(base)
        if ours is None:
            continue
        out[ours if (ours in EDGE_ONLY or not edges) else f"{ours}_edges"] = float(value)
    for key, (ours, factor) in LEGACY_METRICS.items():
        if key in data and ours not in out and isinstance(data[key], (int, float)):
            out[ours] = factor * float(data[key])
    return out


def eigen_set_to_benchmark_units(data: dict) -> dict:
    """A results file of the authors' Eigen metric set alone, in the units of our keys.

    ``cfg/eval/kitti_eigen.yaml`` asks for the ``eigen`` and ``pointcloud`` sets, not ``benchmark``: its AbsRel is a
    fraction, its LogRMSE not x 100, and its SqRel is Eigen's mean((p-t)^2/t). They become AbsRel and LogRMSE x 100
    and ``SqRelEigen`` (our ``sq_rel_eigen``).
    """
    out = dict(data)
    for key in ("AbsRel", "LogRMSE"):
        if isinstance(out.get(key), (int, float)):
            out[key] = 100.0 * out[key]
    if "SqRel" in out:
        out["SqRelEigen"] = out.pop("SqRel")
    return out


def load_yaml(path: Path):
    """A YAML file's content; a parse error is one ``ValueError`` naming the file."""
    try:
        import yaml
    except ImportError:
        raise ValueError(f"{path}: reading the published results needs PyYAML (pip install pyyaml)") from None
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start})") from None
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None


# The authors' experiments and the checkpoint their main table reads of each (api/eval/generate_tables.py ``main``).
EXPERIMENT_CKPT = {"kbr": "last", "benchmark": "best", "midas": "best", "newcrfs": "best"}


def published_ckpt(folder: Path, ckpt: str = "auto", name: str | None = None) -> str:
    """The published checkpoint read for a model folder: ``ckpt``, or under ``auto`` the one it holds.

    ``auto``: a folder whose results files are all of one checkpoint (``*_last_*.yaml`` only, say) gets that one,
    wherever it lies; a folder holding both gets the choice of ``api/eval/generate_tables.py`` ``main`` for the
    experiment it sits in (``EXPERIMENT_CKPT``: ``last`` under ``results/kbr``, ``best`` under the baselines').
    Elsewhere both is ambiguous and ``--ckpt`` must pick.

    Args:
        folder: the model folder (``<experiment>/<model>``, or a copy of one anywhere).
        ckpt: ``auto``, ``last`` or ``best``.
        name: the model's name, for the error.

    Raises:
        ValueError: under ``auto``, a folder outside the authors' experiments that holds both checkpoints.
    """
    if ckpt != "auto":
        return ckpt
    folder = Path(folder)
    held = {m["ckpt"] for p in folder.rglob("*.yaml") if p.parent.name == "results"
            and (m := PUBLISHED_FILE.match(p.name))}
    if len(held) == 1:
        return held.pop()
    experiment = folder.resolve().parent.name
    if held and experiment not in EXPERIMENT_CKPT:
        raise ValueError(f"{name or folder}: {folder} holds both last and best results files: pick one with "
                         "--ckpt last or --ckpt best")
    return EXPERIMENT_CKPT.get(experiment, "best")


# The rows of the authors' main table (api/eval/generate_tables.py ``main``), in its order: the KBR models of
# results/kbr, the self-supervised baselines of results/benchmark, results/midas, and every model of results/newcrfs.
MAIN_TABLE_MODELS = ("base", "fwd", "no_ar_aug", "no_learn_K", "no_rand_supp", "none", "garg", "monodepth2_MS",
                     "diffnet_MS", "hrdepth_MS", "MiDaS", "DPT_Large", "DPT_BEiT_L_512", "newcrfs")


def published_models(root: str | Path, only: list[str] | tuple[str, ...] | None = None) -> list[str]:
    """``NAME=DIR`` sources for the models of one of the authors' experiments (``results/<experiment>``).

    A model is a sub-folder holding ``**/results/*.yaml``; models come in name order, or in the order of ``only``.

    Args:
        root: the experiment folder.
        only: keep just these model names (``MAIN_TABLE_MODELS``: the rows of the authors' main table).

    Raises:
        FileNotFoundError: no such folder, or no model in it.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such published-results folder")
    models = [d for d in sorted(root.iterdir()) if d.is_dir() and any(d.glob("**/results/*.yaml"))]
    if not models:
        raise FileNotFoundError(f"{root}: no model folders with */results/*.yaml (point it at results/<experiment>)")
    if only is not None:
        by_name = {d.name: d for d in models}
        models = [by_name[m] for m in only if m in by_name]
    return [f"{d.name}={d}" for d in models]


def resolve_models(spec: str | None) -> tuple[str, ...] | None:
    """``--published-models``: None (every model), ``main`` (the authors' main table) or ``a,b,...``."""
    if spec is None or spec == "all":
        return None
    if spec == "main":
        return MAIN_TABLE_MODELS
    return tuple(m.strip() for m in spec.split(",") if m.strip())
