"""The library behind ``kbr eval predict`` and ``kbr eval score``: run a model on inputs, score predictions.

``eval.cli`` and ``eval.demo`` call these; torch and the other heavy imports stay inside the functions.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from kbr.eval.metrics import CLOUD_MAX_POINTS

LOG_EVERY_S = 30.0  # off a terminal, a progress line at most this often (plus the first and the last update)


def _progress(total: int, desc: str, unit: str = "images"):
    """Progress on stderr, as a context manager and its ``update(n)`` callback (``n``: items done).

    On a terminal: a transient rich bar with the elapsed and the estimated remaining time. Elsewhere (a pipe, a
    log file): plain lines ``<desc>: n/total <unit>, 12.3 s elapsed, about 45.6 s left``, on the first update,
    then at most every ``LOG_EVERY_S`` seconds, and on the last.
    """
    import contextlib
    import sys
    import time

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    if console.is_terminal:
        p = Progress(TextColumn(desc), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("eta"),
                     TimeRemainingColumn(), transient=True, console=console)
        task = p.add_task(desc, total=total)
        return p, lambda n: p.update(task, completed=n)
    t0, last = time.perf_counter(), [-float("inf")]

    def update(n: int) -> None:
        now = time.perf_counter()
        if n <= 0 or (n < total and now - last[0] < LOG_EVERY_S):  # the first call always passes
            return
        last[0], elapsed = now, now - t0
        left = "" if n >= total else f", about {elapsed / n * (total - n):.1f} s left"
        sys.stderr.write(f"{desc}: {n}/{total} {unit}, {elapsed:.1f} s elapsed{left}\n")
        sys.stderr.flush()

    return contextlib.nullcontext(), update


def _inputs(input_: Path):
    """(sources, viz names, targets or None, image names) for a folder of images or a targets NPZ.

    A targets NPZ's panels are numbered (``00000``, ...); a folder's are named by ``run_predict`` after its depth
    files (``eval.takeaway.takeaway_stems``, which refuses two images of one stem), so its viz names are None.

    The image names, stored in the predictions NPZ as ``names``, are what identifies each image to a user: a folder's
    file names (relative to it), a targets NPZ's image paths as it lists them (relative to its folder, or absolute),
    or ``00000``, ``00001``, ... for a targets NPZ holding pixels.
    """
    from kbr.eval.predict import list_images
    from kbr.eval.targets import load_targets

    if input_.is_dir():
        files = list_images(input_)
        return files, None, None, [p.name for p in files]
    if input_.suffix == ".npz":
        t = load_targets(input_)
        if t.images is None:
            raise ValueError(f"{input_}: this targets NPZ holds no 'images' to predict on")
        numbered = [f"{i:05d}" for i in range(len(t.images))]
        with np.load(input_, allow_pickle=False) as z:  # the paths as the NPZ lists them, before load_targets joins
            listed = z["images"]
            names = [str(x) for x in listed.tolist()] if listed.dtype.kind == "U" else numbered
        return t.images, numbered, t, names
    raise ValueError(f"{input_}: INPUT must be a folder of images or a targets .npz")


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when a GPU is visible, else ``cpu`` (the same default as ``kbr train fit``).

    Raises:
        ValueError: `device` is not ``auto``, ``cpu`` or a ``cuda[:N]`` device, or CUDA was asked for and is missing.
    """
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device != "cpu" and not device.startswith("cuda"):
        raise ValueError(f"--device {device!r}: choose auto, cpu or cuda[:N]")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: no CUDA device is visible (use --device cpu or auto)")
    return device


def run_predict(ckpt: Path, input_: Path, out: Path, size: tuple[int, int] | None = None, viz: Path | None = None,
                batch_size: int = 8, device: str = "auto", viz_range: tuple[float, float] | None = None,
                depth_out: Path | None = None, depth_format: str = "png16", what: str = "depth",
                png_scale: float = 256.0, force: bool = False, ckpt_sha256: str | None = None) -> Path:
    """Library form of ``kbr eval predict``: predict scaled disparity for every input image and save it.

    Args:
        ckpt: the model file (any loader registered in ``eval.predict``).
        input_: a folder of images (sorted by name) or a targets NPZ holding ``images``.
        out: the predictions NPZ to write.
        size: network input (H, W) for every image; default (``eval.sizes.default_sizes``) for a targets NPZ: the
            dataset's KBR size (else 640 wide keeping each image's aspect ratio), resized as the authors' evaluation
            datasets do (PIL bilinear on the 8-bit image); for a folder: each image at the size rule of the
            authors' ``api/quickstart/run.py`` (``eval.sizes.quickstart_size``: landscape 640 wide, portrait 384
            high), resized as it does (torch bilinear on the float image). Our own checkpoints scale these rules
            to the size they were trained at (``data.size``); a model of ``kbr train export`` takes every image at
            the input size it records (``eval.sizes.export_record``). Mixed sizes are saved padded with ``shape``
            (``eval.predict.save_preds``); ``size`` in the NPZ is (2,) or, mixed, (N, 2).
        viz: if given, write a labelled panel PNG per image into this folder (``eval.panel.write_panels``), named as
            the ``depth_out`` files for a folder of images and ``00000.png``, ... for a targets NPZ: input |
            prediction | colour bar, and for a targets NPZ input | aligned prediction | ground truth | bar | AbsRel
            error | bar.
        batch_size: images per forward pass.
        device: ``auto`` (a GPU when there is one), ``cpu`` or ``cuda[:N]``.
        viz_range: a fixed disparity range (lo, hi) for every visualisation (default: each image's 5th-95th
            percentile, ``eval.viz``); with ground truth in 1/m.
        depth_out: if given, one file per image in this folder, named after the image (``<stem>.png``/``.npy``,
            sub-folders kept: ``eval.takeaway.takeaway_stems``), at the image's own size: the disparity upsampled as
            the authors' quickstart does (``eval.takeaway.write_takeaway``).
        depth_format: ``png16`` (uint16 ``value * png_scale``), ``npy`` (float32) or ``both``.
        what: ``depth`` (``1 / disparity``) or ``disparity``, both up to scale.
        png_scale: the 16-bit PNG's scale (256, as KITTI's).
        force: overwrite existing ``depth_out`` and ``viz`` files; without it an existing one is refused before the
            model runs.
        ckpt_sha256: the checkpoint's sha256 when the caller has it (``kbr eval suite``: one hash per run, not
            per dataset); None: computed here.

    The NPZ holds ``pred``, ``size`` (and ``shape`` when mixed) and the provenance: ``names`` (N,) str (``_inputs``),
    ``ckpt`` (the model's absolute path) and ``ckpt_sha256``.

    Returns:
        The predictions path (``out``).

    Raises:
        FileNotFoundError: a missing model or input.
        ValueError: an input that is neither a folder nor a targets NPZ with images, a ``size`` other than the one
            an exported model was traced at, a bad ``depth_*`` option, or a ``depth_out`` file that exists already
            (without ``force``; nothing is written then).
    """
    from kbr.eval.panel import write_panels
    from kbr.eval.predict import load_model, predict, save_preds
    from kbr.eval.sizes import default_sizes, export_record, trained_size
    from kbr.eval.takeaway import TAKEAWAY_WHAT, check_free, takeaway_paths, takeaway_stems, write_takeaway
    from kbr.train.models.weights import sha256  # the checkpoint fingerprint train's records use too

    device = resolve_device(device)
    sources, names, targets, image_names = _inputs(input_)
    stems = None
    if depth_out is not None:  # every check before the model runs: a refusal writes nothing, the NPZ included
        if what not in TAKEAWAY_WHAT:
            raise ValueError(f"--what {what!r}: choose {' or '.join(TAKEAWAY_WHAT)}")
        if not png_scale > 0:
            raise ValueError(f"--png-scale {png_scale}: must be positive")
        if Path(depth_out).exists() and not Path(depth_out).is_dir():
            raise ValueError(f"{depth_out}: not a folder (--depth-out)")
        try:
            stems = takeaway_stems(image_names, sources)
        except ValueError as e:
            raise ValueError(f"{input_}: {e}") from None
        check_free([p for ps in takeaway_paths(depth_out, stems, depth_format) for p in ps], force)
    if viz is not None:  # a folder's panels are named as the depth files are (sub-folders kept, no two alike)
        if names is None:
            try:
                names = [s.as_posix() for s in (stems or takeaway_stems(image_names, sources))]
            except ValueError as e:
                raise ValueError(f"{input_}: {e}") from None
        if Path(viz).exists() and not Path(viz).is_dir():
            raise ValueError(f"{viz}: not a folder (--viz)")
        check_free([Path(viz) / f"{n}.png" for n in names], force, "--viz")
    resample = "pil" if targets is not None else "torch"
    exported = export_record(ckpt) if Path(ckpt).is_file() else None
    if exported is not None:  # a model of `kbr train export`: traced at one input size
        traced = tuple(int(x) for x in exported["input_size"])
        if size is not None and tuple(size) != traced:
            raise ValueError(f"{ckpt}: an exported model takes {traced[0]}x{traced[1]} (its record), not --size "
                             f"{size[0]}x{size[1]}: drop --size, or export again with --size {size[0]}x{size[1]}")
        sizes = [traced] * len(sources)
    elif size is None:
        spec = targets.spec if targets is not None else None
        trained = trained_size(ckpt) if Path(ckpt).is_file() else None
        sizes = default_sizes(sources, spec.size if spec else None, trained, folder=targets is None)
    else:
        sizes = [tuple(size)] * len(sources)
    model = load_model(ckpt, device)
    bar, update = _progress(len(sources), "predict")
    with bar:
        pred = predict(model, sources, sizes, batch_size=batch_size, device=device, progress=update,
                       resample=resample)
    uniform = len(set(sizes)) == 1
    save_preds(out, pred, size=np.asarray(sizes[0] if uniform else sizes, dtype=np.int32),
               names=np.asarray(image_names, dtype=str), ckpt=np.asarray(str(Path(ckpt).resolve())),
               ckpt_sha256=np.asarray(ckpt_sha256 or sha256(ckpt)))
    if depth_out is not None:
        write_takeaway(depth_out, stems, sources, pred, what=what, fmt=depth_format, png_scale=png_scale,
                       force=force)
    if viz is not None:
        write_panels(viz, sources, pred, names, depths=targets, vmin=viz_range[0] if viz_range else None,
                     vmax=viz_range[1] if viz_range else None)
    return out


def suite_conflicts(out: Path, sha: str, align: str, protocol: str, stems: list[str]) -> tuple[list[Path], str | None]:
    """What in `kbr eval suite`'s results folder `out` the run must not replace, or leave beside its own, unasked.

    A results folder is one model's column in `kbr eval table`. Results of another checkpoint there (their
    ``ckpt_sha256`` is another, or they name none) would be replaced for the datasets this run scores and kept for
    the others, one column then mixing two models; a dataset's result at another alignment or protocol would be
    replaced by this run's. Results of the same checkpoint, alignment and protocol are refreshed: a rerun.

    Args:
        out: the results folder (``<out>/<dataset>.json``, ``<out>/preds/<dataset>.npz``).
        sha: this run's checkpoint's sha256.
        align: this run's ``--align``.
        protocol: this run's ``--protocol``.
        stems: the datasets this run scores (the targets NPZs' stems).

    Returns:
        ``(other, why)``: the results and predictions of another (or an unnamed) checkpoint, which ``--force``
        deletes once this run has scored a dataset, and the one-line refusal, None when nothing conflicts.
    """
    from kbr.eval.align import parse_align
    from kbr.eval.table import read_result

    other: list[Path] = []
    why = None
    for path in sorted(out.glob("*.json")):
        try:
            data = read_result(path)
        except OSError:
            continue
        if data is None:
            continue  # not a result of ours: neither replaced nor counted
        theirs = data.get("ckpt_sha256")
        if theirs != sha:
            other.append(path)
            why = why or (f"holds results of another checkpoint ({path.name}: "
                          + (f"sha256 {str(theirs)[:12]}" if theirs else "no checkpoint named")
                          + f", this model: {sha[:12]})")
        elif path.stem in stems and (str(data.get("align")) != str(parse_align(align))
                                     or data.get("protocol") != protocol):
            why = why or (f"holds {path.name} scored with --align {data.get('align')} --protocol "
                          f"{data.get('protocol')}, which this run (--align {align} --protocol {protocol}) would "
                          "replace")
    for path in sorted((out / "preds").glob("*.npz")):
        if path.name.endswith(".tmp.npz"):
            continue  # `save_preds`' temporary file, left by a killed run: not a result
        try:
            with np.load(path, allow_pickle=False) as z:  # (the fingerprint alone: `pred` is not decompressed)
                theirs = str(z["ckpt_sha256"].item()) if "ckpt_sha256" in z.files else None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # cut, empty, not a zip: its model is unknown
            theirs = None
        if theirs != sha:
            other.append(path)
            named = f"sha256 {theirs[:12]}" if theirs else "no checkpoint named"
            why = why or f"holds predictions of another checkpoint (preds/{path.name}: {named}, this model: {sha[:12]})"
    return other, why


def run_score(preds: Path, targets: Path, out: Path | None = None, align: str = "lsqr", min_depth: float = 1e-3,
              max_depth: float | None = None, crop: str = "auto", cloud: bool | None = None,
              cloud_stride: int | None = None,
              model: str | None = None, jobs: int = 1, cloud_max_points: int | None = CLOUD_MAX_POINTS,
              chamfer: bool = True, protocol: str = "kbr", fallback: str = "zero") -> dict:
    """Library form of ``kbr eval score``: score a predictions NPZ against a targets NPZ.

    Args:
        preds: predictions NPZ (``pred`` (N, h, w) scaled disparity).
        targets: targets NPZ (``depth``, ``K``, ...).
        out: if given, the result is also written here as JSON (atomically).
        align: ``lsqr``, ``median``, ``none`` or a fixed scale.
        min_depth: smallest valid depth (m).
        max_depth: largest valid depth (m); default: the dataset's (KBR) value.
        crop: ``auto`` (the dataset's, as the protocol applies it: ``DatasetSpec.crop_for``), ``eigen``, ``nyud``
            or ``none``.
        cloud: point-cloud metrics; default: what the targets say, else on.
        cloud_stride: query every n-th point of the clouds; None = the protocol's (``kbr``: 2, ``corrected``: 1).
        model: model name stored in the result; default: the checkpoint path the predictions NPZ records
            (``ckpt``, beside ``ckpt_sha256``, which the result also holds), None for an NPZ without it.
        jobs: worker processes.
        cloud_max_points: cap on the points queried per cloud (the stride is raised above it; see
            ``eval.metrics``); None or 0 = no cap.
        chamfer: compute the (exact, slower) chamfer distance with the point-cloud metrics.
        protocol: ``kbr`` (the published pipeline) or ``corrected`` (``eval.protocol``); it must match the protocol
            the targets were converted with, when they record one.
        fallback: what a degenerate fit becomes: ``zero`` (as the authors) or ``median``.

    Returns:
        The result dict: dataset, model, preds, targets, then what ``eval.score.score`` returns. Progress, one
        step per image with the estimated time left, goes to stderr.

    Raises:
        FileNotFoundError: a missing predictions or targets file.
        ValueError: malformed inputs or options, targets converted under the other protocol, or no image with a
            valid pixel (``eval.score.NothingScored``: the message names the predictions file).
    """
    from kbr.eval.align import parse_align
    from kbr.eval.predict import load_preds
    from kbr.eval.protocol import check_protocol
    from kbr.eval.score import NothingScored, ScoreConfig, score
    from kbr.eval.takeaway import load_pred_meta
    from kbr.eval.targets import load_targets

    check_protocol(protocol)
    t = load_targets(targets)
    if t.protocol is not None and t.protocol != protocol:
        raise ValueError(f"{targets}: converted with --protocol {t.protocol}, scored with --protocol {protocol}: "
                         f"score with --protocol {t.protocol} or convert again with --protocol {protocol}")
    p = load_preds(preds)
    meta = load_pred_meta(preds)  # NPZs written before the provenance fields hold none: None
    if model is None:
        model = meta["ckpt"]
    spec = t.spec
    if crop == "auto":
        crop = spec.crop_for(protocol) if spec else "none"
    if max_depth is None and spec:
        max_depth = spec.max_depth
    if cloud is None:
        cloud = t.cloud if t.cloud is not None else True
    a = parse_align(align)
    cfg = ScoreConfig(align=a if isinstance(a, str) else float(a), min_depth=min_depth, max_depth=max_depth,
                      crop=crop, cloud=cloud, cloud_stride=cloud_stride, cloud_max_points=cloud_max_points or None,
                      chamfer=chamfer, protocol=protocol, fallback=fallback)
    bar, update = _progress(len(t), "score")
    done = iter(range(1, len(t) + 1))
    with bar:
        try:
            result = score(p, t, cfg, progress=lambda _: update(next(done)), jobs=jobs)
        except NothingScored as e:
            raise NothingScored(f"{preds}: {e} against {targets}") from None
    result = {"dataset": t.dataset or Path(targets).stem, "model": model,
              **({"ckpt_sha256": meta["ckpt_sha256"]} if meta["ckpt_sha256"] else {}), "preds": str(preds),
              "targets": str(targets), **{k: v for k, v in result.items() if k != "dataset"}}
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(out)
    return result
