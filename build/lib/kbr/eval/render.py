"""Rendering an ``eval.table.Table``: Markdown, LaTeX, CSV, the table as an image, and a bar chart.

``eval.table`` builds the table (the per-seed values, the mean rank and the relative improvement); this module only
draws it. Conventions in every format: the reference row is marked with ``*``, the best entry of a column is in
bold, an entry no result file gave is ``-`` (never 0: the chart leaves its bar out and writes ``n/a``), and an entry
built from fewer seeds than its row has elsewhere says so, ``12.34 (2/3)``: 2 of the row's 3 seeds.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from kbr.eval.metrics import HIGHER_IS_BETTER
from kbr.eval.table import Table

LABELS = {"abs_rel": "AbsRel", "f_score_10": "F", "delta_1.25": "δ<1.25"}
LATEX_LABELS = {"abs_rel": r"Rel$\downarrow$", "f_score_10": r"F$\uparrow$", "delta_1.25": r"$\delta_{1.25}\uparrow$"}


def label(col: tuple[str, str]) -> str:
    """``<dataset> <metric><arrow>``, e.g. ``nyud AbsRel↓``."""
    ds, k = col
    return f"{ds} {LABELS.get(k, k)}{'↑' if k in HIGHER_IS_BETTER else '↓'}"


def cell(table: Table, m: str, col: tuple[str, str], precision: int = 2, pm: str = " ± ") -> str:
    """One entry: ``mean ± std`` over seeds, ``-`` when missing, ``(k/n)`` when from k of the row's n seeds."""
    mu, sd = table.mean(m, col), table.std(m, col)
    if math.isnan(mu):
        return "-"
    text = f"{mu:.{precision}f}" + ("" if math.isnan(sd) else f"{pm}{sd:.{precision}f}")
    k, n = len(table.values[m].get(col, [])), table.n_seeds(m)
    return text + (f" ({k}/{n})" if k < n else "")


def _fewer_seeds(table: Table) -> bool:
    return any(0 < len(table.values[m].get(c, [])) < table.n_seeds(m) for m in table.models for c in table.columns)


def best(table: Table, col: tuple[str, str]) -> str | None:
    """The model with the best mean in ``col`` (None when no model has one)."""
    sign = 1.0 if col[1] in HIGHER_IS_BETTER else -1.0
    vals = {m: table.mean(m, col) for m in table.models if not math.isnan(table.mean(m, col))}
    return max(vals, key=lambda m: sign * vals[m]) if vals else None


def _number(x: float, fmt: str) -> str:
    return "-" if math.isnan(x) else format(x, fmt)


def caption(table: Table) -> str:
    """The table's caption: protocol, alignment, the multi-task columns, the SYNS-Patches split, the notes."""
    rank = ("the metric columns and the improvement column, as the authors' generate_tables.py"
            if table.protocol == "kbr" else "the metric columns")
    syns = [ds for ds in dict.fromkeys(d for d, _ in table.columns) if ds.startswith("syns_")]
    split = f" SYNS-Patches: the {' and '.join(s.removeprefix('syns_') for s in syns)} split." if syns else ""
    seeds = " (k/n): from k of the row's n seeds." if _fewer_seeds(table) else ""
    notes = "".join(f" {n}" for n in table.notes)
    return (f"Protocol: {table.protocol}. Alignment: {table.align}. Rank: mean over {rank}. Impr.: mean relative "
            f"improvement over {table.ref} (*).{split}{seeds}{notes}")


def to_markdown(table: Table, precision: int = 2) -> str:
    """Markdown; the best entry of each column in bold, the reference row marked with *."""
    head = ["Model", "Rank↓", "Impr.%↑"] + [label(c) for c in table.columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    top = {col: best(table, col) for col in table.columns}
    for m in table.models:
        cells = [m + (" *" if m == table.ref else ""), _number(table.rank[m], ".2f"),
                 _number(table.improvement[m], "+.2f")]
        for col in table.columns:
            c = cell(table, m, col, precision, " ± ")
            cells.append(f"**{c}**" if top[col] == m and len(table.models) > 1 else c)
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(caption(table))
    return "\n".join(lines) + "\n"


def _tex(s: str) -> str:
    return s.replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")


def to_latex(table: Table, precision: int = 2) -> str:
    """A ``tabular`` with a dataset header row over the metric columns; best entries in bold."""
    datasets = list(dict.fromkeys(ds for ds, _ in table.columns))
    spans = [sum(1 for d, _ in table.columns if d == ds) for ds in datasets]
    out = [f"% {caption(table)}", r"\begin{tabular}{l" + "r" * (2 + len(table.columns)) + "}", r"\toprule"]
    out.append(" & " + r"\multicolumn{2}{c}{MT} & " + " & ".join(
        rf"\multicolumn{{{n}}}{{c}}{{{_tex(ds)}}}" for ds, n in zip(datasets, spans)) + r" \\")
    out.append(r"Model & Rank$\downarrow$ & \%$\uparrow$ & " + " & ".join(
        LATEX_LABELS.get(k, _tex(k)) for _, k in table.columns) + r" \\")
    out.append(r"\midrule")
    top = {col: best(table, col) for col in table.columns}
    for m in table.models:
        cells = [_tex(m), _number(table.rank[m], ".2f"), _number(table.improvement[m], "+.2f")]
        for col in table.columns:
            c = cell(table, m, col, precision, r" $\pm$ ")
            cells.append(rf"\textbf{{{c}}}" if top[col] == m and len(table.models) > 1 else c)
        out.append(" & ".join(cells) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out) + "\n"


def to_csv(table: Table) -> str:
    """One row per model: seeds, rank, improvement, then the mean, std and seed count of each column."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["model", "n_seeds", "mean_rank", "rel_improvement_pct"]
               + [f"{ds}/{k}/{s}" for ds, k in table.columns for s in ("mean", "std", "n")])
    for m in table.models:
        row = [m, table.n_seeds(m), table.rank[m], table.improvement[m]]
        for col in table.columns:
            row += [table.mean(m, col), table.std(m, col), len(table.values[m].get(col, []))]
        w.writerow(["" if isinstance(x, float) and math.isnan(x) else x for x in row])
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return matplotlib, plt


def table_image(table: Table, path: Path, precision: int = 2) -> Path:
    """The table itself as a PNG (the Markdown's rows and columns, the best entries in bold, the caption below)."""
    _, plt = _pyplot()
    head = ["Model", "Rank↓", "Impr.%↑"] + [_wrap(label(c)) for c in table.columns]
    top = {col: best(table, col) for col in table.columns}
    rows, bold = [], []
    for i, m in enumerate(table.models):
        rows.append([m + (" *" if m == table.ref else ""), _number(table.rank[m], ".2f"),
                     _number(table.improvement[m], "+.2f")] + [cell(table, m, c, precision) for c in table.columns])
        bold += [(i + 1, j + 3) for j, c in enumerate(table.columns) if top[c] == m and len(table.models) > 1]
    width = max(6.0, 1.1 * len(head) + 1.0)
    fig, ax = plt.subplots(figsize=(width, 0.9 + 0.35 * (len(rows) + 2)))
    ax.axis("off")
    t = ax.table(cellText=rows, colLabels=head, loc="center", cellLoc="center")
    t.auto_set_font_size(False)
    t.set_fontsize(7)
    t.scale(1.0, 1.6)
    for (r, c), tc in t.get_celld().items():
        if r == 0 or (r, c) in bold:
            tc.set_text_props(fontweight="bold")
        if r == 0:
            tc.set_height(tc.get_height() * 1.8)
    fig.text(0.01, 0.02, caption(table), fontsize=6, wrap=True)
    return _save(fig, plt, path)


def _wrap(text: str, width: int = 12) -> str:
    """A column header on short lines: the dataset name broken at underscores, the metric below it."""
    ds, _, metric = text.rpartition(" ")
    lines, line = [], ""
    for part in ds.split("_"):
        if line and len(line) + len(part) + 1 > width:
            lines.append(line + "_")
            line = part
        else:
            line = f"{line}_{part}" if line else part
    return "\n".join([*lines, line, metric])


def bar_chart(table: Table, path: Path) -> Path:
    """A PNG chart with one panel per metric column: a bar per model (std error bars across seeds).

    A model without a value in a column gets no bar and an ``n/a`` label, never a bar at zero.
    """
    matplotlib, plt = _pyplot()
    n = len(table.columns)
    ncols = min(n, 4)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.6 * nrows), squeeze=False)
    colours = matplotlib.colormaps["tab10"](np.arange(len(table.models)) % 10)
    for ax, col in zip(axes.ravel(), table.columns):
        mu = np.array([table.mean(m, col) for m in table.models])
        sd = np.array([0.0 if math.isnan(table.std(m, col)) else table.std(m, col) for m in table.models])
        have = ~np.isnan(mu)
        x = np.arange(len(mu))
        ax.bar(x[have], mu[have], yerr=sd[have], color=colours[have], capsize=3)
        for i in x[~have]:
            ax.text(i, 0, "n/a", ha="center", va="bottom", fontsize=7, color="grey")
        ax.set_title(label(col), fontsize=9)
        ax.set_xticks(x, table.models, rotation=30, ha="right", fontsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.tight_layout()
    return _save(fig, plt, path)


def _save(fig, plt, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def write_table(table: Table, out: Path, stem: str = "table") -> dict[str, Path]:
    """Write ``<stem>.md``, ``.tex``, ``.csv``, ``.png`` (the table drawn) and ``<stem>_chart.png`` into ``out``.

    Returns:
        The paths by format: ``md``, ``tex``, ``csv``, ``png``, ``chart``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / f"{stem}.md", "tex": out / f"{stem}.tex", "csv": out / f"{stem}.csv"}
    paths["md"].write_text(to_markdown(table))
    paths["tex"].write_text(to_latex(table))
    paths["csv"].write_text(to_csv(table))
    paths["png"] = table_image(table, out / f"{stem}.png")
    paths["chart"] = bar_chart(table, out / f"{stem}_chart.png")
    return paths
