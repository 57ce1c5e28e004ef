"""Multi-model result tables in the KBR style, from our metrics JSONs and the authors' published results.

Per dataset the table keeps AbsRel (lower is better) and F-Score at 10 cm (higher is better), or
delta < 1.25 where the dataset has no point-cloud metrics (DIODE, NYUD-v2, TUM). Several metrics files for
one model and dataset (seeds) become mean +- std. Two multi-task columns lead the table: the mean rank over
the metric columns (1 = best; ties share the mean rank) and the mean relative improvement (%) over the
reference row (positive = better than the reference). This is jspenmar/slowtv_monodepth
``api/eval/generate_tables.py`` (``filter_df``, ``get_df_mean``, ``compute_rel_improvement``,
``compute_mean_rank``); under the ``kbr`` protocol the mean rank also counts the improvement column, as there
(``add_multitask_metrics`` inserts it before ranking), under ``corrected`` it does not.

The authors' per-seed results YAMLs are read too (their names, units and checkpoints: ``eval.published``), so a
new model can sit beside the published baselines without re-running them. Each published model's checkpoint is
picked as ``generate_tables.py`` ``main`` does: ``last`` for the KBR models, ``best`` for the baselines, and the
stereo-scaled KITTI files of the self-supervised baselines, which have no ``lsqr`` one there; a model folder that
holds one checkpoint's files alone gets that one wherever it lies (``eval.published.published_ckpt``). A NaN in
one of their files is left out, with a warning, and the other seeds are averaged, as their pandas mean does.

Rendering (Markdown, LaTeX, CSV, PNG) is ``eval.render``.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kbr.eval.metrics import HIGHER_IS_BETTER
from kbr.eval.protocol import DEFAULT_PROTOCOL, check_protocol
from kbr.eval.published import (
    PUBLISHED_DATASETS,
    PUBLISHED_FILE,
    eigen_set_to_benchmark_units,
    load_yaml,
    published_ckpt,
    published_metrics,
)
from kbr.eval.targets import DATASETS, HEADLINE, canonical_dataset


@dataclass
class Table:
    """Rows are models, columns (dataset, metric); ``values[model][column]`` lists the per-seed values."""

    models: list[str]
    columns: list[tuple[str, str]]
    values: dict[str, dict[tuple[str, str], list[float]]]
    ref: str
    align: str
    protocol: str = DEFAULT_PROTOCOL
    rank: dict[str, float] = field(default_factory=dict)
    improvement: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # shown in the caption (e.g. which entries are stereo-scaled)

    def mean(self, model: str, col: tuple[str, str]) -> float:
        """Mean over seeds of ``model`` in column ``col`` (NaN when it has no value)."""
        v = self.values[model].get(col, [])
        return float(np.mean(v)) if v else math.nan

    def std(self, model: str, col: tuple[str, str]) -> float:
        """Sample standard deviation over seeds (NaN with fewer than two)."""
        v = self.values[model].get(col, [])
        return float(np.std(v, ddof=1)) if len(v) > 1 else math.nan

    def n_seeds(self, model: str) -> int:
        """The most seeds ``model`` has in any column."""
        return max((len(v) for v in self.values[model].values()), default=0)


def parse_source(spec: str) -> tuple[str, Path]:
    """``NAME=DIR`` or ``DIR`` (the model is then named after the folder)."""
    if "=" in spec:
        name, _, folder = spec.partition("=")
        return name, Path(folder)
    return Path(spec).resolve().name, Path(spec)


def _finite_metrics(metrics: dict, path: Path) -> dict:
    bad = [k for k, v in metrics.items() if not isinstance(v, (int, float)) or not math.isfinite(v)]
    if bad:
        warnings.warn(f"{path}: {', '.join(bad[:5])} not a finite number: left out of the table", UserWarning,
                      stacklevel=3)
    return {k: v for k, v in metrics.items() if k not in bad}


def _finite_published(data: dict, path: Path) -> dict:
    """An authors' results file without its NaN (or inf) metrics, each named in a warning.

    Their ``generate_tables.py`` averages the seeds with a pandas mean, which skips a NaN: the cell is the mean of
    the other seeds (and says from how many), never NaN.
    """
    bad = [k for k, v in data.items() if isinstance(v, float) and not math.isfinite(v) and published_metrics({k: 1.0})]
    if bad:
        warnings.warn(f"{path}: {', '.join(bad[:5])} is {'NaN' if math.isnan(data[bad[0]]) else data[bad[0]]}: left "
                      "out, the other seeds averaged (as the authors' pandas mean)", UserWarning, stacklevel=3)
    return {k: v for k, v in data.items() if k not in bad}


def read_result(path: Path) -> dict | None:
    """A metrics JSON (``kbr eval score``'s, with a ``metrics`` dict), or None for any other JSON or non-JSON file.

    Raises:
        OSError: the file cannot be read.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("metrics"), dict) else None


def load_results(sources: list[str], align: str = "lsqr", ckpt: str = "auto") -> list[dict]:
    """Collect the results under each source folder (recursively) that were scored with ``align``.

    Two kinds of file are read: our metrics JSONs (``kbr eval score``) and the authors' published results YAMLs,
    ``results/<dataset>_<ckpt>_<align>.yaml`` (their dataset and metric names mapped to ours). Under ``ckpt`` =
    ``auto`` a published model without an ``lsqr`` file for a dataset falls back on its ``stereo`` one, as the
    authors' table takes the stereo-scaled KITTI rows of their self-supervised baselines (``generate_tables.py``:
    ``mode='stereo'`` for ``benchmark``); the record then says ``align: stereo``.

    Warns (``UserWarning``) when a model has no result at ``align`` where it has some at another alignment or
    checkpoint (``constant: no lsqr results; found median``), when a file holds a NaN metric (left out: the other
    seeds are averaged, as the authors' pandas mean does), and when a file holds no finite metric.

    Args:
        sources: ``DIR`` or ``NAME=DIR``, one folder per model (seeds below it).
        align: the alignment to keep (``lsqr``, ``median``, a number, or a published mode name such as ``stereo``).
        ckpt: the published checkpoint to keep: ``auto`` (``published_ckpt``), ``last`` or ``best``.

    Returns:
        Records ``{model, dataset, metrics, path, protocol, align}``.

    Raises:
        FileNotFoundError: a source folder is missing.
        ValueError: one folder holds results of more than one checkpoint (their ``ckpt_sha256``): seeds are
            folders of their own.
    """
    records = []
    for spec in sources:
        model, folder = parse_source(spec)
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such results folder")
        found: dict[str, set[str]] = {}  # dataset -> what else was there ("median", "best lsqr", ...)
        mine = []
        made_by: dict[Path, dict[str, Path]] = {}  # folder -> ckpt_sha256 -> its first result there
        for path in sorted(folder.rglob("*.json")):
            data = read_result(path)
            if data is None:
                continue  # not a metrics file (e.g. a config)
            if data.get("ckpt_sha256"):
                made_by.setdefault(path.parent, {}).setdefault(str(data["ckpt_sha256"]), path)
            dataset = canonical_dataset(data.get("dataset") or path.stem)
            if str(data.get("align")) != str(align):
                found.setdefault(dataset, set()).add(str(data.get("align")))
                continue
            metrics = _finite_metrics(data["metrics"], path)
            if not metrics:
                warnings.warn(f"{path}: no metrics (nothing was scored): left out of the table", UserWarning,
                              stacklevel=2)
                continue
            mine.append({"model": model, "dataset": dataset, "metrics": metrics, "path": str(path),
                         "protocol": data.get("protocol"), "align": str(align)})
        for where, shas in made_by.items():  # (seeds are folders of their own below the model's: averaged)
            if len(shas) > 1:  # one run's folder, two models (results copied together): refused, never averaged
                raise ValueError(f"{where}: results of {len(shas)} checkpoints (" + ", ".join(
                    f"{p.name}: sha256 {sha[:12]}" for sha, p in shas.items()) + "): one `kbr eval suite` folder "
                    "holds one checkpoint's results; keep each model's (or seed's) in a folder of its own")
        want = published_ckpt(folder, ckpt, model)
        files: dict[tuple[str, str], list[Path]] = {}  # (dataset, align) -> files of the wanted checkpoint
        for path in sorted(folder.rglob("*.yaml")):
            m = PUBLISHED_FILE.match(path.name)
            if not m or path.parent.name != "results":
                continue
            dataset = PUBLISHED_DATASETS.get(m["dataset"], m["dataset"])
            if m["ckpt"] != want:
                found.setdefault(dataset, set()).add(f"{m['ckpt']} {m['align']}")
                continue
            files.setdefault((dataset, m["align"]), []).append(path)
        for dataset in dict.fromkeys(d for d, _ in files):
            used = str(align)
            if (dataset, used) not in files and ckpt == "auto" and used == "lsqr" and (dataset, "stereo") in files:
                used = "stereo"
            for a in {a for d, a in files if d == dataset} - {used}:
                found.setdefault(dataset, set()).add(f"{want} {a}")
            for path in files.get((dataset, used), []):
                data = load_yaml(path)
                if isinstance(data, dict):
                    if dataset == "kitti_eigen" and "MAE" not in data:
                        data = eigen_set_to_benchmark_units(data)
                    metrics = published_metrics(_finite_published(data, path))
                    if not metrics:
                        warnings.warn(f"{path}: no metrics: left out of the table", UserWarning, stacklevel=2)
                        continue
                    mine.append({"model": model, "dataset": dataset, "metrics": metrics, "path": str(path),
                                 "protocol": "kbr", "align": used})
        have = {r["dataset"] for r in mine}
        missing = {d: sorted(v) for d, v in found.items() if d not in have}
        if missing and not mine:
            warnings.warn(f"{model}: no {align} results; found {', '.join(sorted(set().union(*missing.values())))}",
                          UserWarning, stacklevel=2)
        elif missing:
            warnings.warn(f"{model}: no {align} results for " + "; ".join(
                f"{d} (found {', '.join(v)})" for d, v in missing.items()), UserWarning, stacklevel=2)
        records += mine
    return records


def _dataset_order(names) -> list[str]:
    known = [d for d in DATASETS if d in names]
    return known + sorted(set(names) - set(known))


def resolve_datasets(spec: str | None) -> list[str] | None:
    """``--datasets``: None (every dataset found), ``headline`` (the nine of the KBR tables) or ``a,b,...``."""
    if spec is None or spec == "all":
        return None
    if spec == "headline":
        return list(HEADLINE)
    return [canonical_dataset(PUBLISHED_DATASETS.get(d.strip(), d.strip())) for d in spec.split(",") if d.strip()]


def table_protocol(records: list[dict], protocol: str | None = None) -> str:
    """The protocol a table is built under: ``protocol``, else the one its records state (default ``kbr``).

    Raises:
        ValueError: the records state different protocols and none is given.
    """
    stated = {r["protocol"] for r in records if r.get("protocol")}
    if protocol is not None:
        check_protocol(protocol)
        if stated - {protocol}:
            warnings.warn(f"a --protocol {protocol} table holds results scored under --protocol "
                          f"{', '.join(sorted(stated - {protocol}))}: those numbers are not comparable",
                          UserWarning, stacklevel=2)
        return protocol
    if len(stated) > 1:
        raise ValueError(f"results scored under different protocols ({', '.join(sorted(stated))}) are not comparable; "
                         "pass --protocol to build the table anyway")
    return stated.pop() if stated else DEFAULT_PROTOCOL


def build_table(records: list[dict], ref: str, models: list[str] | None = None, align: str = "lsqr",
                protocol: str | None = None, datasets: list[str] | None = None) -> Table:
    """Arrange records into a ``Table`` and compute the multi-task columns.

    Args:
        records: from ``load_results``.
        ref: the reference model of the relative improvement.
        models: the rows, in order (default: as the records come).
        align: shown in the caption.
        protocol: ``kbr`` (the mean rank counts the improvement column, as the authors) or ``corrected``;
            default: the protocol the records state (``table_protocol``).
        datasets: keep only these datasets, in this order (``HEADLINE`` for the paper's nine).

    Raises:
        ValueError: no records, ``ref`` is not one of the models, or mixed protocols.
    """
    if datasets is not None:
        records = [r for r in records if r["dataset"] in datasets]
    if not records:
        raise ValueError(f"no metrics files scored with align={align!r}")
    protocol = table_protocol(records, protocol)
    models = models or list(dict.fromkeys(r["model"] for r in records))
    if ref not in models:
        raise ValueError(f"--ref {ref!r} is not one of the models: {', '.join(models)}")
    names = {r["dataset"] for r in records}
    order = [d for d in datasets if d in names] if datasets is not None else _dataset_order(names)
    columns = []
    for ds in order:
        recs = [r for r in records if r["dataset"] == ds]
        columns.append((ds, "abs_rel"))
        # F-Score where any model has it (generate_tables.py filter_df), else delta < 1.25
        second = "f_score_10" if any("f_score_10" in r["metrics"] for r in recs) else "delta_1.25"
        if any(second in r["metrics"] for r in recs):
            columns.append((ds, second))
    values = {m: {} for m in models}
    for r in records:
        if r["model"] in values:
            for col in columns:
                if col[0] == r["dataset"] and col[1] in r["metrics"]:
                    values[r["model"]].setdefault(col, []).append(float(r["metrics"][col[1]]))
    table = Table(models, columns, values, ref, str(align), protocol)
    if not any(values[ref].values()):
        warnings.warn(f"--ref {ref} has no {align} results in these columns: the improvement column is empty "
                      "(pick another --ref, or the alignment its results have)", UserWarning, stacklevel=2)
    other = {}
    for r in records:
        if r["model"] in values and r.get("align") not in (None, str(align)):
            other.setdefault(r["align"], {}).setdefault(r["model"], set()).add(r["dataset"])
    for a, by_model in other.items():
        table.notes.append(f"{a} alignment (the authors' table): " + "; ".join(
            f"{m} on {', '.join(sorted(ds))}" for m, ds in by_model.items()) + ".")
    table.improvement = relative_improvement(table)
    table.rank = mean_rank(table, with_improvement=protocol == "kbr")
    return table


def _ranks(vals: dict[str, float], higher_is_better: bool) -> dict[str, float]:
    """Rank 1 = best, ties averaged (pandas ``rank(method='average')``); NaN entries get no rank."""
    sign = 1.0 if higher_is_better else -1.0
    vals = {m: v for m, v in vals.items() if not math.isnan(v)}
    return {m: sum(1 for w in vals.values() if sign * w > sign * v) + (sum(1 for w in vals.values() if w == v) + 1) / 2
            for m, v in vals.items()}


def mean_rank(table: Table, with_improvement: bool = False) -> dict[str, float]:
    """Mean over the metric columns of each model's rank (1 = best, ties averaged; missing entries skipped).

    Args:
        table: the table (``table.improvement`` filled when ``with_improvement``).
        with_improvement: also rank the improvement column (higher is better) and count it as one more column,
            as the authors' ``generate_tables.py`` does (the ``kbr`` protocol).
    """
    ranks = {m: [] for m in table.models}
    for col in table.columns:
        for m, r in _ranks({m: table.mean(m, col) for m in table.models}, col[1] in HIGHER_IS_BETTER).items():
            ranks[m].append(r)
    if with_improvement:
        for m, r in _ranks({m: table.improvement.get(m, math.nan) for m in table.models}, True).items():
            ranks[m].append(r)
    return {m: float(np.mean(r)) if r else math.nan for m, r in ranks.items()}


def relative_improvement(table: Table) -> dict[str, float]:
    """Mean over metric columns of ``sign * (m - ref) / |ref|`` in % (positive = better than the reference)."""
    out = {}
    for m in table.models:
        imp = []
        for col in table.columns:
            v, r = table.mean(m, col), table.mean(table.ref, col)
            if not (math.isnan(v) or math.isnan(r) or r == 0):
                sign = 1.0 if col[1] in HIGHER_IS_BETTER else -1.0
                imp.append(100.0 * sign * (v - r) / abs(r))
        out[m] = float(np.mean(imp)) if imp else math.nan
    return out
