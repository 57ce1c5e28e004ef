"""``kbr train``: fit KBR-style models from curated datasets, export a trained depth net.

Exit status: 0 on success (and for a resumed run that had already finished), 2 on invalid input (unknown config,
bad override, unknown encoder, unusable dataset, a resume on other data or one that would change the schedule, an
export that would overwrite a file), 130 / 143 when SIGINT / SIGTERM stopped the run (after saving ``last.pt``: the
same command resumes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(help="Train KBR-style self-supervised depth models on curated datasets, export them.",
                  no_args_is_help=True, add_completion=False)
Opt = typer.Option


def _fail(msg: str) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(2)


@app.command()
def fit(
    config: Annotated[str, Opt("--config", "-c", help="a name in train/configs/ (kbr, kbr_pp, tiny, ...) or a "
                                                      "YAML path")] = "kbr",
    data: Annotated[list[Path], Opt("--data", help="curated dataset folder DIR/<dataset> (repeat to mix); its "
                                                   "folder name, or a prefix of it, picks the per-dataset values "
                                                   "(data.sizes, data.n_per_epoch, data.k_max: cribstv_mytours "
                                                   "takes cribstv's, else default), printed at the start")] = ...,
    out: Annotated[Path, Opt("--out", help="run directory (resumes from its last.pt; Ctrl-C or SIGTERM saves "
                                           "it)")] = ...,
    max_steps: Annotated[int | None, Opt("--max-steps", min=1, help="stop after N optimizer steps; the LR "
                                                                     "schedule never changes with it (it comes from "
                                                                     "optim.epochs or optim.total_steps)")] = None,
    device: Annotated[str, Opt("--device", help="cpu, cuda or auto")] = "auto",
    seed: Annotated[int | None, Opt("--seed", help="run seed (overrides the config's)")] = None,
    set_: Annotated[list[str] | None, Opt("--set", help="override a config value: KEY=VALUE, e.g. "
                                                        "optim.lr=2e-4 (repeatable)")] = None,
    no_resume: Annotated[bool, Opt("--no-resume", help="start over even if OUT/last.pt exists")] = False,
    no_progress: Annotated[bool, Opt("--no-progress", help="no progress bar (or, off a terminal, no progress "
                                                           "lines)")] = False,
    init: Annotated[Path | None, Opt("--init", help="start every net this checkpoint holds from it (a kbr "
                                                    "last.pt/best.pt or the KBR authors' Lightning .ckpt: the depth "
                                                    "net, and the pose net where present); optimizer fresh; ignored "
                                                    "when OUT resumes")] = None,
    init_nets: Annotated[str | None, Opt("--init-nets", help="the nets --init fills: depth, pose or depth,pose "
                                                             "(default; the others start from "
                                                             "model.*.pretrained)")] = None,
) -> None:
    """Train: writes OUT/{config.yaml, log.jsonl, last.pt, best.pt}."""
    from kbr.train.config import ConfigError, load_config
    from kbr.train.data import DataError

    if device not in ("cpu", "cuda", "auto"):
        raise _fail(f"--device {device!r}: choose cpu, cuda or auto")
    overrides = list(set_ or [])
    if seed is not None:
        overrides.append(f"seed={seed}")
    try:
        cfg = load_config(config, overrides)
    except ConfigError as e:
        raise _fail(str(e)) from None
    for d in data:
        if not (d / "index" / "frames.parquet").is_file():
            raise _fail(f"--data {d}: no index/frames.parquet (pass DIR/<dataset> of a curated dataset)")
    if init_nets is not None and init is None:
        raise _fail(f"--init-nets {init_nets}: needs --init CKPT")
    if init is not None and not init.is_file():
        raise _fail(f"--init {init}: no such checkpoint")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise _fail("--device cuda: no CUDA device")
    from kbr.train.distributed import cleanup, is_main_process
    from kbr.train.trainer import fit as run_fit

    try:
        summary = run_fit(cfg, data, out, device=device, max_steps=max_steps, resume=not no_resume,
                          progress=not no_progress, init=init, config_name=config,
                          init_nets=tuple(x.strip() for x in (init_nets or "depth,pose").split(",") if x.strip()))
    except (ConfigError, DataError) as e:
        raise _fail(str(e)) from None
    finally:
        cleanup()
    if not is_main_process():
        return
    if summary["already_finished"]:
        n, total = summary["steps"], summary["total_steps"]
        more = (f"; its schedule runs to step {total}: a larger --max-steps goes on" if n < total else
                " (the end of its schedule); --no-resume starts over")
        typer.echo(f"{out}: already finished at step {n}{more}")
        return
    _summary(summary, out)
    if summary.get("interrupted"):
        typer.echo(f"{summary['interrupted']}: stopped at step {summary['steps']} (epoch {summary['epoch']}) and saved "
                   f"{out / 'last.pt'}; run the same command to resume", err=True)
        raise typer.Exit(143 if summary["interrupted"] == "SIGTERM" else 130)


def _summary(s: dict, out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"kbr train: {out}", show_header=False)
    if s.get("best_step") is not None:
        best = f"{s['best']:.4g} (step {s['best_step']})"
    else:  # no validation point reached yet: no best.pt
        nxt = s.get("next_validation")
        best = f"none yet (the first validation is at step {nxt})" if nxt is not None else "none"
    for k, v in (("steps", s["steps"]), ("epoch", f"{s['epoch']}/{s['epochs']}"), ("skipped", s["skipped"]),
                 ("loss", s["loss"]), ("best", best), ("samples/s", s["samples_per_s"]), ("seconds", s["seconds"]),
                 ("resumed", s["resumed"]), ("world size", s["world_size"])):
        t.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    console = Console()
    console.print(t)
    for message in s.get("warnings", []):  # a collapsed run still lowers its loss: these say so
        console.print(f"[yellow]warning: {message}", highlight=False, markup=True)


@app.command("export")
def export(
    ckpt: Annotated[Path, typer.Argument(help="a kbr train checkpoint (RUN/best.pt or RUN/last.pt) or the KBR "
                                              "authors' Lightning kbr.ckpt")],
    format_: Annotated[str, Opt("--format", help="torchscript (torch.jit.load, no kbr needed) or onnx (needs "
                                                  "onnx and onnxscript; onnxruntime runs it)")] = "torchscript",
    out: Annotated[Path | None, Opt("--out", help="the file to write (default: beside CKPT, e.g. "
                                                  "RUN/best.torchscript.pt); its record goes to OUT.json")] = None,
    size: Annotated[str | None, Opt("--size", help="the input HxW it is traced and checked at (default: the size "
                                                   "the checkpoint was trained at, data.size)")] = None,
    force: Annotated[bool, Opt("--force", help="overwrite OUT and OUT.json when they exist")] = False,
) -> None:
    """Export the depth net as a model that runs without kbr: (B,3,H,W) RGB in [0,1] -> (B,1,H,W) disparity.

    The input size, the ImageNet mean and std (applied inside) and the depth range are recorded in OUT.json and
    inside the file; `kbr eval predict OUT` reads them.
    """
    hw = None
    if size is not None:
        try:
            hw = tuple(int(x) for x in size.lower().split("x"))
        except ValueError:
            hw = ()
        if len(hw) != 2 or min(hw) < 1:
            raise _fail(f"--size {size!r}: expected HxW, e.g. 384x640")
    from kbr.train.export_model import ExportError, export_model

    try:
        path, rec = export_model(ckpt, out, format_, hw, force)
    except ExportError as e:
        raise _fail(str(e)) from None
    h, w = rec["input_size"]
    label = {"torchscript": "TorchScript", "onnx": "ONNX"}[rec["format"]]
    diff = rec["max_abs_difference"]
    checked = f"{diff:.2g} from the checkpoint's net" if diff is not None else "not checked (no onnxruntime)"
    typer.echo(f"{path}: {label}, input 1x3x{h}x{w} RGB in [0, 1] (any batch), output scaled disparity, depth "
               f"{rec['min_depth']:g}-{rec['max_depth']:g}; max difference {checked}; record in {path}.json")


@app.command("configs")
def configs() -> None:
    """List the bundled configs."""
    from kbr.train.config import list_configs

    for name in list_configs():
        typer.echo(name)


@app.command("show-batch")
def show_batch(
    config: Annotated[str, Opt("--config", "-c", help="a name in train/configs/ or a YAML path")] = "kbr",
    data: Annotated[list[Path], Opt("--data", help="curated dataset folder DIR/<dataset> (repeat to mix)")] = ...,
    out: Annotated[Path, Opt("--out", help="folder for batch.png and batch.json")] = ...,
    n: Annotated[int, Opt("--n", min=1, help="samples to show")] = 16,
    seed: Annotated[int | None, Opt("--seed", help="run seed (overrides the config's)")] = None,
    set_: Annotated[list[str] | None, Opt("--set", help="override a config value: KEY=VALUE (repeatable)")] = None,
) -> None:
    """Show the first training samples of a run: OUT/batch.png (stored frame + crop, network views), OUT/batch.json."""
    from kbr.train.config import ConfigError, load_config
    from kbr.train.data import DataError

    overrides = list(set_ or []) + ([f"seed={seed}"] if seed is not None else [])
    try:
        cfg = load_config(config, overrides)
    except ConfigError as e:
        raise _fail(str(e)) from None
    for d in data:
        if not (d / "index" / "frames.parquet").is_file():
            raise _fail(f"--data {d}: no index/frames.parquet (pass DIR/<dataset> of a curated dataset)")
    from kbr.train.show_batch import show_batch as run_show

    try:
        records = run_show(cfg, data, out, n=n)
    except DataError as e:
        raise _fail(str(e)) from None
    typer.echo(f"{out / 'batch.png'}, {out / 'batch.json'}: {len(records)} samples")
