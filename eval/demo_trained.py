"""The demo's last act: score the model the demo just trained, beside references, on exact depth.

``python -m kbr.eval.demo_trained OUT --data demo/data/corridor --run demo/runs/tiny`` takes the held-out
(``split == val``) frames of the curated corridor (``eval.synth.corridor``, rendered with the default
``Corridor``: grid frame k is source frame k), renders their exact depth and writes a targets NPZ like any
benchmark converter. Then, through the same library calls as ``kbr eval predict|score|table``:

1. predicts with the trained checkpoint (``RUN/last.pt``) at the run's network size;
2. scores it (least squares, the KBR protocol) beside two reference rows: ``constant`` (one depth everywhere:
   what a collapsed net predicts, and the floor a trained net must clear) and ``row_prior`` (disparity grows
   linearly from the image centre to the top and bottom rows: a hand-made corridor prior);
3. writes the table (``OUT/tables/table.{md,tex,csv,png}``, the constant as the reference row) and a panel
   ``OUT/panel.png``: input | prediction | ground truth | AbsRel error, labelled, with colour bars, for a few
   held-out frames.

It returns (and prints) a verdict: the trained model's AbsRel against the constant's. A model that does not beat
the constant clearly (at most ``LEARNED`` = 0.9x its AbsRel) is reported in red, and the exit status is 1, so a
broken training run is never shown as a table alone. The constant row is median-scaled (lsqr cannot fit a
constant), so it sits a little above the least-squares best constant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

PANEL_FRAMES = 4
# "Learned depth" needs an AbsRel at most this share of the constant's: a collapsed or untrained net, whose nearly
# constant output lsqr still fits a little, lands within a few per cent of the constant (0.98x at initialisation).
LEARNED = 0.9


def build_corridor_prior(path: Path) -> Path:
    """Script and save ``row_prior``: (B, 3, H, W) -> (B, 1, H, W), disparity ``0.05 + |row - 0.5|``."""
    import torch

    from kbr.eval.demo import save_scripted

    class CorridorPrior(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            b, _, h, w = x.shape
            rows = torch.linspace(0.0, 1.0, h, device=x.device, dtype=x.dtype)
            disp = (rows - 0.5).abs() + 0.05
            return disp.view(1, 1, h, 1).expand(b, 1, h, w).contiguous()

    return save_scripted(CorridorPrior(), path)


def held_out(data: Path) -> tuple[list[Path], list[int]]:
    """(image paths, source frame numbers) of the ``split == val`` frames of a curated dataset folder."""
    from kbr.eval.demo import held_out_rows

    index = Path(data) / "index" / "frames.parquet"
    if not index.is_file():
        raise FileNotFoundError(f"{index}: not a curated dataset (run `kbr curate all` first)")
    rows = held_out_rows(index)
    if not rows:
        raise ValueError(f"{index}: no held-out (split == val) frames")
    return [r["path"] for r in rows], [r["frame"] for r in rows]


def panel(path: Path, images: list[Path], depth: np.ndarray, pred: np.ndarray, n: int = PANEL_FRAMES) -> Path:
    """Write labelled rows ``input | prediction | ground truth | bar | AbsRel error | bar`` (``eval.panel``).

    The prediction is aligned to the ground truth as it is scored (least squares, median scaling where that fit is
    degenerate) and drawn on the ground truth's disparity range, so equal colours are equal depths.
    """
    from PIL import Image

    from kbr.eval.panel import panel_row, stack_rows
    from kbr.eval.predict import read_image
    from kbr.eval.score import ScoreConfig

    cfg = ScoreConfig(max_depth=80.0, cloud=False, fallback="median")
    picks = np.linspace(0, len(images) - 1, min(n, len(images))).round().astype(int)
    rows = [panel_row(read_image(images[i]), pred[i], depth[i], cfg) for i in picks]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(stack_rows(rows)).save(path)
    return path


def run(out: Path, data: Path, run_dir: Path, device: str = "cpu") -> dict:
    """Score the trained run and the references; returns the verdict (see the module docstring).

    Args:
        out: output folder.
        data: the curated corridor (``<root>/corridor``).
        run_dir: the ``kbr train fit`` output folder (``last.pt`` inside).
        device: torch device for prediction.

    Returns:
        ``{"trained": AbsRel, "constant": AbsRel, "row_prior": AbsRel, "beats_constant": bool, "table": paths,
        "panel": path}`` (AbsRel in %).
    """
    import warnings

    import yaml

    from kbr.eval.predict import load_preds, save_preds
    from kbr.eval.render import write_table
    from kbr.eval.runner import run_predict, run_score
    from kbr.eval.score import EvalWarning
    from kbr.eval.synth.corridor import Corridor, render_depth
    from kbr.eval.table import build_table, load_results
    from kbr.eval.targets import save_targets

    out, run_dir = Path(out), Path(run_dir)
    ckpt = run_dir / "last.pt"
    if not ckpt.is_file():
        raise FileNotFoundError(f"{ckpt}: no trained model (run `kbr train fit` first)")
    size = tuple(yaml.safe_load((run_dir / "config.yaml").read_text())["data"]["size"])
    images, frames = held_out(data)
    scene = Corridor()
    depth = render_depth(scene, frames)
    targets = save_targets(out / "targets" / "corridor.npz", depth, scene.K, images=images, dataset="corridor",
                           cloud=False)

    preds = out / "preds"
    run_predict(ckpt, targets, preds / "tiny.npz", size=size, device=device)
    prior = build_corridor_prior(out / "models" / "row_prior.pt")
    run_predict(prior, targets, preds / "row_prior.npz", size=size, device=device)
    save_preds(preds / "constant.npz", np.ones_like(load_preds(preds / "tiny.npz")))
    scores = {}
    for name in ("tiny", "row_prior", "constant"):
        with warnings.catch_warnings():
            if name == "constant":  # a constant has no lsqr fit by design: median scaling is the point
                warnings.simplefilter("ignore", EvalWarning)
            res = run_score(preds / f"{name}.npz", targets, out / "results" / name / "corridor.json",
                            max_depth=80.0, model=name, cloud=False, fallback="median")
        scores[name] = float(res["metrics"]["abs_rel"])
    sources = [f"{m}={out / 'results' / m}" for m in ("tiny", "row_prior", "constant")]
    table = build_table(load_results(sources), ref="constant", models=["tiny", "row_prior", "constant"])
    paths = write_table(table, out / "tables")
    pan = panel(out / "panel.png", images, depth, load_preds(preds / "tiny.npz"))
    return {"trained": scores["tiny"], "constant": scores["constant"], "row_prior": scores["row_prior"],
            "beats_constant": scores["tiny"] <= LEARNED * scores["constant"], "table": paths, "panel": pan}


def main(argv: list[str] | None = None) -> None:
    """Run from the command line: print the table and the verdict; exit 1 when the model does not beat a constant.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).
    """
    from rich.console import Console

    ap = argparse.ArgumentParser(prog="python -m kbr.eval.demo_trained", description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="output folder")
    ap.add_argument("--data", type=Path, required=True, help="the curated corridor (<root>/corridor)")
    ap.add_argument("--run", type=Path, required=True, help="the kbr train fit output folder")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    console = Console(highlight=False, soft_wrap=True)
    try:
        res = run(args.out, args.data, args.run, args.device)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print(res["table"]["md"].read_text())
    ratio = res["trained"] / res["constant"]
    line = (f"trained tiny: AbsRel {res['trained']:.2f} % against {res['constant']:.2f} % for a constant depth "
            f"({ratio:.2f}x) and {res['row_prior']:.2f} % for the row prior")
    if res["beats_constant"]:
        console.print(f"[green]{line}: the model learned depth.[/green]")
    else:
        console.print(f"[bold red]{line}: the trained model does NOT beat a constant depth (it needs "
                      f"{LEARNED:.1f}x or less); training failed (see {args.run / 'log.jsonl'} for "
                      f"warnings).[/bold red]")
    print("written: " + ", ".join(str(p) for p in [*res["table"].values(), res["panel"]]))
    if not res["beats_constant"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
