"""``kbr eval``: convert benchmarks, export predictions, score them, and build tables.

Exit status: 0 on success, 2 on invalid input (a bad option, a missing or malformed file).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Annotated

import typer

from kbr.eval.metrics import CLOUD_MAX_POINTS
from kbr.eval.protocol import DEFAULT_PROTOCOL
from kbr.eval.runner import run_predict, run_score

app = typer.Typer(help="Score depth models zero-shot: convert -> predict -> score -> table.", no_args_is_help=True,
                  add_completion=False)

Out = Annotated[Path, typer.Option("--out", "-o", help="output file (an existing one is refused without --force)")]
Force = Annotated[bool, typer.Option("--force", help="replace OUT if it exists (else refused, nothing written)")]
Size = Annotated[str | None, typer.Option("--size", help="network input HxW (default: the dataset's KBR size; for a "
                                          "folder the authors' quickstart rule: 640 wide, or 384 high if portrait)")]
Protocol = Annotated[str, typer.Option("--protocol", help="kbr: the published KBR pipeline, quirks included; "
                                       "corrected: the quirks fixed (see the README's protocol table; where the "
                                       "authors' KITTI Eigen differs from monodepth2's: docs/evaluation.md)")]


def _fail(msg: str) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(2)


def _free(out: Path, force: bool) -> None:
    """Refuse an --out that is a folder, or a file that exists unless `force` (before any work: nothing written)."""
    if out.is_dir():
        raise _fail(f"--out {out}: a folder; --out names the file to write")
    if (out.exists() or out.is_symlink()) and not force:
        raise _fail(f"--out {out} exists: nothing was written (--force replaces it)")


def _parse_size(size: str | None) -> tuple[int, int] | None:
    if size is None:
        return None
    try:
        h, w = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise _fail(f"--size {size!r}: expected HxW, e.g. 192x640") from None
    if h <= 0 or w <= 0:
        raise _fail(f"--size {size!r}: must be positive")
    return h, w


def _parse_range(spec: str | None) -> tuple[float, float] | None:
    if spec is None:
        return None
    try:
        lo, hi = (float(x) for x in spec.split(":"))
    except ValueError:
        raise _fail(f"--viz-range {spec!r}: expected LO:HI, e.g. 0:0.5") from None
    if not hi > lo:
        raise _fail(f"--viz-range {spec!r}: HI must exceed LO")
    return lo, hi


@app.command("predict")
def predict_cmd(
    ckpt: Annotated[Path, typer.Argument(help="the model: a `kbr train` checkpoint (best.pt or last.pt), the KBR "
                                         "authors' Lightning checkpoint (kbr.ckpt), or a TorchScript file that maps "
                                         "(B,3,H,W) RGB in [0,1] to (B,1,H,W) or (B,H,W) disparity")],
    input_: Annotated[Path, typer.Argument(metavar="INPUT", help="folder of images (sorted by name) or a targets "
                                           "NPZ holding 'images'")],
    out: Out = Path("preds.npz"),
    size: Size = None,
    viz: Annotated[Path | None, typer.Option("--viz", help="write labelled PNGs here: input | disparity | colour "
                                             "bar, each on its own 5th-95th percentile; on a targets NPZ input | "
                                             "aligned prediction | ground truth | bar | AbsRel error | bar")] = None,
    viz_range: Annotated[str | None, typer.Option("--viz-range", metavar="LO:HI", help="one fixed disparity range "
                                                  "for every --viz image, e.g. 0:0.5")] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = 8,
    device: Annotated[str, typer.Option("--device", help="auto (a GPU when there is one), cpu or cuda[:N]")] = "auto",
    depth_out: Annotated[Path | None, typer.Option("--depth-out", help="also write one file per image here, named "
                                                   "after the image (sub-folders kept), at the image's own size: "
                                                   "the disparity upsampled as the authors' quickstart does "
                                                   "(bilinear, align_corners=False)")] = None,
    depth_format: Annotated[str | None, typer.Option("--depth-format", help="png16 (uint16 = value x --png-scale, 0 "
                                                     "= none; default) | npy (float32) | both")] = None,
    what: Annotated[str | None, typer.Option("--what", help="depth (1 / disparity; default) | disparity; up to "
                                             "scale either way (monocular)")] = None,
    png_scale: Annotated[float | None, typer.Option("--png-scale", help="the 16-bit PNG's scale: value = png / "
                                                    "scale (default 256, as KITTI: depth to 256 in 1/256 steps)")]
    = None,
    force: Annotated[bool, typer.Option("--force", help="replace OUT, --depth-out and --viz files that exist "
                                        "(else refused, nothing written)")] = False,
) -> None:
    """Predict depth for a folder of images (or a targets NPZ's images): writes OUT with 'pred' (N, h, w).

    'pred' is the model's scaled disparity at the network input size; `kbr eval score` resizes and aligns it. OUT also holds each image's name ('names') and the checkpoint ('ckpt', 'ckpt_sha256'). --depth-out DIR writes each image's depth at its own size (docs/evaluation.md).
    """  # noqa: E501 (one line: rich rewraps a docstring's lines but keeps its breaks)
    if depth_out is None:
        given = [f for f, v in (("--depth-format", depth_format), ("--what", what), ("--png-scale", png_scale))
                 if v is not None]
        if given:
            raise _fail(f"{given[0]}: needs --depth-out DIR")
    hw, lo_hi = _parse_size(size), _parse_range(viz_range)
    _free(out, force)
    try:
        run_predict(ckpt, input_, out, hw, viz, batch_size, device, lo_hi,
                    depth_out=depth_out, depth_format=depth_format or "png16", what=what or "depth",
                    png_scale=256.0 if png_scale is None else png_scale, force=force)
    except (FileNotFoundError, ValueError) as e:
        raise _fail(str(e)) from None
    import numpy as np

    with np.load(out) as z:
        sizes = sorted({tuple(x) for x in z["shape"].tolist()}) if "shape" in z.files else []
        n = len(z["pred"])
    mixed = (f" at {len(sizes)} sizes ({', '.join(f'{h}x{w}' for h, w in sizes)}: zero-padded, each true size in "
             "'shape')") if sizes else ""
    takeaway = (f"; {n} {what or 'depth'} maps ({depth_format or 'png16'}) at the images' own sizes in {depth_out}"
                if depth_out else "")
    typer.echo(f"{out}: predictions written{mixed}" + (f"; visualisations in {viz}" if viz else "") + takeaway)


def _summary(result: dict) -> str:
    keys = [k for k in ("abs_rel", "rmse", "delta_1.25", "f_score_10", "chamfer", "edge_acc", "edge_comp")
            if k in result["metrics"]]
    body = "  ".join(f"{k}={result['metrics'][k]:.3f}" for k in keys)
    return (f"{result['dataset']} [{result['align']}, {result.get('protocol')}] {result['n_scored']}/"
            f"{result['n_images']} images in {result['seconds']:.1f} s: {body}")


@app.command("score")
def score_cmd(
    preds: Annotated[Path, typer.Argument(help="predictions NPZ ('pred' (N, h, w) scaled disparity)")],
    targets: Annotated[Path, typer.Argument(help="targets NPZ ('depth', 'K', ...)")],
    out: Out = Path("metrics.json"),
    align: Annotated[str, typer.Option("--align", help="lsqr | median | none | <fixed scale>")] = "lsqr",
    min_depth: Annotated[float, typer.Option("--min-depth", min=0)] = 1e-3,
    max_depth: Annotated[float | None, typer.Option("--max-depth", help="default: the dataset's (KBR) value")] = None,
    crop: Annotated[str, typer.Option("--crop", help="auto (the dataset's, as the protocol applies it) | eigen | "
                                      "nyud | none")] = "auto",
    cloud: Annotated[bool | None, typer.Option("--cloud/--no-cloud", help="point-cloud metrics (default: what "
                                               "the targets say)")] = None,
    cloud_stride: Annotated[int | None, typer.Option("--cloud-stride", min=1, help="query every n-th point of each "
                                                     "cloud (default: the protocol's: kbr 2, as the authors; "
                                                     "corrected 1, every point)")] = None,
    cloud_max_points: Annotated[int, typer.Option(
        "--cloud-max-points", min=0, help="cap on the points queried per cloud: an image with N valid pixels uses the "
        "stride max(S, ceil(N / cap)), S = --cloud-stride; the stride used is in the metrics JSON. The default "
        "(2**21: a dense 1080x1920 map) leaves every standard benchmark exact. 0 = no cap")] = CLOUD_MAX_POINTS,
    chamfer: Annotated[bool, typer.Option("--chamfer/--no-chamfer", help="the exact chamfer distance; it needs "
                                          "the distance of every point, so --no-chamfer is much faster on poor "
                                          "predictions (the F-Scores are the same)")] = True,
    model: Annotated[str | None, typer.Option("--model", help="model name stored in the JSON (default: the "
                                              "checkpoint path the predictions NPZ records)")] = None,
    jobs: Annotated[int, typer.Option("--jobs", "-j", min=1, help="worker processes")] = 1,
    protocol: Protocol = DEFAULT_PROTOCOL,
    fallback: Annotated[str, typer.Option("--fallback", help="a degenerate fit: zero (scale = shift = 0, as the "
                                          "authors) | median (median scaling); flagged in the JSON either way")]
    = "zero",
    force: Force = False,
) -> None:
    """Score predictions: resize -> mask (min, max) -> align -> clip -> metrics per image -> mean.

    Progress, with the estimated time left, goes to stderr (plain lines when stderr is not a terminal).
    """
    from kbr.eval.score import EvalWarning

    _free(out, force)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", EvalWarning)
        try:
            result = run_score(preds, targets, out, align, min_depth, max_depth, crop, cloud, cloud_stride, model,
                               jobs, cloud_max_points=cloud_max_points, chamfer=chamfer, protocol=protocol,
                               fallback=fallback)
        except (FileNotFoundError, ValueError) as e:
            raise _fail(str(e)) from None
    for w in caught:
        typer.echo(f"warning: {w.message}", err=True)
    typer.echo(_summary(result))
    typer.echo(f"{out}: metrics written")


@app.command("table")
def table_cmd(
    results: Annotated[list[str] | None, typer.Argument(metavar="[RESULTS_DIR]...", help="one folder per model "
                                                        "(seeds below it; our metrics JSONs or the authors' "
                                                        "results YAMLs); NAME=DIR renames")] = None,
    ref: Annotated[str, typer.Option("--ref", help="reference model for the relative improvement")] = ...,
    out: Annotated[Path, typer.Option("--out", "-o", help="folder for table.{md,tex,csv,png}")] = Path("tables"),
    align: Annotated[str, typer.Option("--align", help="use results scored with this alignment")] = "lsqr",
    published: Annotated[list[Path] | None, typer.Option(
        "--published", help="the authors' results/<experiment> folder (e.g. results/kbr): each model in it is a "
        "row, after RESULTS_DIR's (repeatable)")] = None,
    published_models_: Annotated[str | None, typer.Option(
        "--published-models", help="keep these --published models: main (the rows of the authors' main table: the "
        "six KBR models, garg, monodepth2_MS, diffnet_MS, hrdepth_MS, MiDaS, DPT_Large, DPT_BEiT_L_512, newcrfs) or "
        "a comma list; default: all")] = None,
    ckpt: Annotated[str, typer.Option("--ckpt", help="published results of this checkpoint: auto (the one a model "
                                      "folder holds; where it holds both, as the authors' main table: last for "
                                      "results/kbr models, best for the baselines, whose KITTI rows are "
                                      "stereo-scaled), last or best")] = "auto",
    datasets: Annotated[str | None, typer.Option("--datasets", help="headline (the nine datasets of the KBR "
                                                 "tables), or a comma list; default: every dataset found")] = None,
    protocol: Annotated[str | None, typer.Option("--protocol", help="kbr (the mean rank counts the improvement "
                                                 "column, as the authors) | corrected; default: the results'")]
    = None,
) -> None:
    """Build the KBR-style table: AbsRel and F-Score (or delta<1.25) per dataset, mean rank, improvement."""
    from kbr.eval.align import parse_align
    from kbr.eval.published import published_models, resolve_models
    from kbr.eval.render import write_table
    from kbr.eval.table import build_table, load_results, parse_source, resolve_datasets

    error = None
    with warnings.catch_warnings(record=True) as caught:  # shown after the table is built, or before its error
        warnings.simplefilter("always", UserWarning)
        try:
            sources = list(results or [])
            for root in published or []:
                sources += published_models(root, resolve_models(published_models_))
            if not sources:
                raise ValueError("no results: give RESULTS_DIR or --published")
            if ckpt not in ("auto", "last", "best"):
                raise ValueError(f"--ckpt {ckpt!r}: choose auto, last or best")
            try:
                a = parse_align(align)
            except ValueError:
                if not align.isidentifier():  # a published mode name such as stereo
                    raise
                a = align
            records = load_results(sources, a if isinstance(a, str) else float(a), ckpt=ckpt)
            table = build_table(records, ref, [parse_source(s)[0] for s in sources], align=str(align),
                                protocol=protocol, datasets=resolve_datasets(datasets))
        except (FileNotFoundError, ValueError) as e:
            error = str(e)
    for w in caught:
        typer.echo(f"warning: {w.message}", err=True)
    if error is not None:
        raise _fail(error)
    paths = write_table(table, out)
    typer.echo(paths["md"].read_text())
    typer.echo("written: " + ", ".join(str(p) for p in paths.values()))


@app.command("convert")
def convert_cmd(
    dataset: Annotated[str, typer.Argument(help="kitti_eigen_benchmark | kitti_eigen | kitti_eigen_zhou | syns_val | "
                                           "syns_test | ddad | diode_indoors | diode_outdoor | sintel | nyud | tum | "
                                           "mannequin | rgbd (your own images and depth maps: --opt depth_scale=N, "
                                           "min_depth, max_depth, dataset; docs/evaluation.md)")],
    src: Annotated[Path, typer.Argument(help="the dataset's root, as unpacked from its official archives")],
    out: Out = Path("targets.npz"),
    split: Annotated[Path | None, typer.Option("--split", help="split file (each dataset's default and format: "
                                               "docs/datasets.md)")] = None,
    limit: Annotated[int | None, typer.Option("--limit", min=0, help="first N items (0 = all)")] = None,
    images: Annotated[Path | None, typer.Option("--images", help="separate image root (Sintel)")] = None,
    opt: Annotated[list[str] | None, typer.Option("--opt", help="converter option KEY=VALUE, e.g. pass=clean, "
                                                  "camera=CAMERA_01, depth_root=DIR, all_frames=1")] = None,
    protocol: Protocol = DEFAULT_PROTOCOL,
    force: Force = False,
) -> None:
    """Convert an official dataset layout into a targets NPZ (it records the protocol).

    SRC is the folder the dataset's official archives unpack to. docs/datasets.md shows each dataset's folder tree, which files are read, the split files and the --opt options.
    """  # noqa: E501 (one line: rich rewraps a docstring's lines but keeps its breaks)
    from kbr.eval.datasets import MissingDataset, convert

    _free(out, force)
    options = {}
    for item in opt or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise _fail(f"--opt {item!r}: expected KEY=VALUE")
        options[key] = int(value) if value.lstrip("-").isdigit() else value
    if split is not None:
        options["split"] = split
    if limit is not None:
        options["limit"] = limit
    if images is not None:
        options["images"] = str(images)
    try:
        n = convert(dataset, src, out, protocol=protocol, **options)
    except (MissingDataset, TypeError, ValueError) as e:
        raise _fail(f"{dataset}: {e}") from None
    typer.echo(f"{out}: {n} {dataset} items (protocol {protocol})")


@app.command("suite")
def suite_cmd(
    ckpt: Annotated[Path, typer.Argument(help="model (see 'predict')")],
    targets_dir: Annotated[Path, typer.Argument(help="folder of converted targets NPZs (<dataset>.npz)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="results folder for this model")] = Path("results/model"),
    align: Annotated[str, typer.Option("--align")] = "lsqr",
    device: Annotated[str, typer.Option("--device", help="auto (a GPU when there is one), cpu or cuda[:N]")] = "auto",
    protocol: Protocol = DEFAULT_PROTOCOL,
    force: Annotated[bool, typer.Option("--force", help="let this model's results replace OUT's of another checkpoint "
                                        "(deleted once a dataset is scored) or of another --align/--protocol")] = False,
) -> None:
    """Predict -> score for every targets NPZ in TARGETS_DIR into OUT/<dataset>.json (tables: `kbr eval table`).

    OUT holds one model's results: results there of another checkpoint, or a dataset's at another --align or
    --protocol, are refused before any work unless --force; the same model's are refreshed. A dataset that fails is
    skipped with its reason; a model that cannot be loaded, or no dataset scored, is an error (exit 2).
    """
    from kbr.eval.align import parse_align
    from kbr.eval.predict import ModelLoadError
    from kbr.eval.protocol import check_protocol
    from kbr.eval.runner import suite_conflicts
    from kbr.eval.score import EvalWarning
    from kbr.train.models.weights import sha256

    try:
        check_protocol(protocol)
        parse_align(align)
    except ValueError as e:
        raise _fail(str(e)) from None

    found = sorted(p for p in targets_dir.glob("*.npz")) if targets_dir.is_dir() else []
    if not found:
        raise _fail(f"{targets_dir}: no targets NPZs (convert some with 'kbr eval convert')")
    if out.exists() and not out.is_dir():
        raise _fail(f"--out {out}: not a folder; --out names the results folder")
    sha = sha256(ckpt) if ckpt.is_file() else None  # (a missing model is said by predict, once)
    stems = [t.stem for t in found]
    if sha is not None and (why := suite_conflicts(out, sha, align, protocol, stems)[1]) and not force:
        raise _fail(f"--out {out} {why}: nothing was written (--force replaces them, or choose another --out)")
    skipped = []
    for t in found:
        try:
            preds = run_predict(ckpt, t, out / "preds" / t.name, device=device, ckpt_sha256=sha)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", EvalWarning)
                result = run_score(preds, t, out / f"{t.stem}.json", align=align, model=out.name, protocol=protocol)
        except ModelLoadError as e:  # the same for every dataset: stop at once
            raise _fail(str(e)) from None
        except (FileNotFoundError, ValueError) as e:
            typer.echo(f"skipped {t.name}: {e}", err=True)
            skipped.append(t.name)
            continue
        typer.echo(_summary(result))
    if len(skipped) == len(found):
        raise _fail(f"{targets_dir}: no dataset could be scored ({len(found)} of {len(found)} skipped); no metrics "
                    f"JSON written to {out}")
    if force and sha is not None:  # another model's results go once this one's are in: none stays beside them
        other = suite_conflicts(out, sha, align, protocol, stems)[0]
        for path in other:
            path.unlink()
        if other:
            typer.echo(f"--force: deleted {len(other)} result file(s) of another checkpoint from {out}", err=True)
    if skipped:
        typer.echo(f"warning: {len(skipped)} of {len(found)} datasets skipped ({', '.join(skipped)}): no metrics JSON "
                   "for them", err=True)
