"""``kbr train export``: a checkpoint's depth net as a file that runs without kbr (TorchScript, or ONNX).

The exported model is :class:`~kbr.train.export.DisparityModel`, traced at one input size: (B, 3, H, W) RGB in
[0, 1] at that size (any batch) -> (B, 1, H, W) scaled disparity in [1 / max_depth, 1 / min_depth] (depth is its
inverse, up to the scale a monocular net cannot know). The ImageNet standardisation happens inside, as in training.
What a user needs to feed it is recorded twice, as the same JSON (:func:`export_record`): inside the file (the
TorchScript archive's extra file ``kbr.json``, the ONNX model's metadata ``kbr.json``) and beside it
(``<file>.json``): the input size, mean and std, the depth range, the checkpoint it came from and the run's
``provenance`` (``train.provenance``). ``kbr eval predict`` reads it (``eval.predict.export_record``) and feeds every
image at the recorded size.

A traced model is checked against the checkpoint's net on a random batch before it is written (the largest
difference is recorded). Files are written by temporary name and rename; an existing file (the model or its record)
is never overwritten without ``force``, nor the checkpoint itself. ONNX needs ``onnx`` and ``onnxscript`` (torch's
exporter; ``onnxruntime`` to check it and to run it).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import torch

from kbr.train.models.encoders import IMAGENET_MEAN, IMAGENET_STD

RECORD = "kbr.json"  # the record's name inside the file (read by kbr.eval.predict.export_record)
FORMATS = {"torchscript": "torchscript.pt", "onnx": "onnx"}  # format -> the default file's suffix
LIGHTNING_SIZE = (384, 640)  # the KBR authors' training size: a Lightning checkpoint's default input
TOLERANCE = 1e-5  # the largest difference from the checkpoint's net an export may have


class ExportError(ValueError):
    """An export that cannot be made: one line naming the file or option."""


def record_path(model: str | Path) -> Path:
    """The record written beside an exported model: ``<model>.json``."""
    return Path(f"{model}.json")


def default_out(ckpt: str | Path, fmt: str) -> Path:
    """Where ``kbr train export CKPT`` writes without ``--out``: beside the checkpoint (``best.torchscript.pt``)."""
    ckpt = Path(ckpt)
    return ckpt.with_name(f"{ckpt.stem}.{FORMATS[fmt]}")


def _load(ckpt: Path) -> tuple[torch.nn.Module, dict, tuple[int, int]]:
    """(the depth net as a ``DisparityModel``, what the record says of its source, the trained input size)."""
    from kbr.train.checkpoints import is_lightning_checkpoint, load_checkpoint
    from kbr.train.export import is_kbr_checkpoint, load_depth_net, load_lightning_depth_net
    from kbr.train.models.weights import sha256

    if not ckpt.is_file():
        raise ExportError(f"{ckpt}: no such checkpoint")
    source = {"checkpoint": str(ckpt.resolve()), "sha256": sha256(ckpt)}
    try:
        if is_kbr_checkpoint(ckpt):
            ck = load_checkpoint(ckpt)
            model = load_depth_net(ckpt)
            size = tuple(int(x) for x in ck["config"]["data"]["size"])
            return model, {**source, "kind": ck.get("kind"), "step": ck.get("step"), "epoch": ck.get("epoch"),
                           "score": ck.get("score"), "provenance": ck.get("provenance")}, size
        if is_lightning_checkpoint(ckpt):
            return load_lightning_depth_net(ckpt), {**source, "kind": "lightning"}, LIGHTNING_SIZE
    except ValueError as e:
        raise ExportError(str(e)) from None
    raise ExportError(f"{ckpt}: not a kbr train checkpoint (last.pt, best.pt) nor the KBR authors' Lightning "
                      "checkpoint")


def export_record(model: torch.nn.Module, source: dict, fmt: str, size: tuple[int, int]) -> dict:
    """The JSON recorded inside and beside an exported model (without ``max_abs_difference``, added once checked).

    Args:
        model: the ``DisparityModel`` exported.
        source: the checkpoint it came from (path, sha256, kind, step, epoch, score, provenance).
        fmt: ``torchscript`` or ``onnx``.
        size: the input (h, w).
    """
    import kbr

    net = model.depth_net
    provenance = source.pop("provenance", None)
    enc = getattr(net, "encoder", None)
    return {"format": fmt, "input_size": [int(size[0]), int(size[1])],
            "input": f"(B, 3, {size[0]}, {size[1]}) float32 RGB in [0, 1]; the ImageNet standardisation (mean, std) "
                     "is applied inside",
            "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
            "output": "(B, 1, H, W) scaled disparity in [1 / max_depth, 1 / min_depth]; depth = 1 / disparity (up to "
                      "scale)",
            "min_depth": float(net.min_depth), "max_depth": float(net.max_depth),
            "decoder": getattr(net, "decoder_name", None), "encoder": type(enc).__name__ if enc is not None else None,
            "source": source, "provenance": provenance, "kbr": kbr.__version__, "torch": str(torch.__version__)}


def _check_free(paths: list[Path], ckpt: Path, force: bool) -> None:
    for p in paths:
        if p.resolve() == ckpt.resolve():
            raise ExportError(f"{p}: is the checkpoint itself: choose another --out")
        if p.exists() and not force:
            raise ExportError(f"{p} exists: choose another --out, or --force to overwrite it")


def _trace(model: torch.nn.Module, x: torch.Tensor) -> torch.jit.ScriptModule:
    with warnings.catch_warnings(), torch.no_grad():  # the tracer's notes on shapes taken as constants
        warnings.simplefilter("ignore")
        return torch.jit.trace(model, x, check_trace=False)


def _onnx(model: torch.nn.Module, x: torch.Tensor, path: Path) -> None:
    try:
        import onnx  # noqa: F401  (torch's exporter needs both)
        import onnxscript  # noqa: F401
    except ImportError:
        raise ExportError("--format onnx needs the onnx and onnxscript packages (pip install onnx onnxscript; "
                          "onnxruntime runs the model)") from None
    import contextlib
    import io

    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):  # the exporter's progress lines
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (x,), str(path), dynamo=True, input_names=["image"], output_names=["disparity"],
                          dynamic_shapes={"x": {0: torch.export.Dim("batch", min=1, max=1024)}}, external_data=False,
                          verbose=False)


def _onnx_check(path: Path, x: torch.Tensor) -> torch.Tensor | None:
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return torch.from_numpy(session.run(None, {session.get_inputs()[0].name: x.numpy()})[0])


def _onnx_record(path: Path, text: str) -> None:
    import onnx

    m = onnx.load(str(path))
    entry = m.metadata_props.add()
    entry.key, entry.value = RECORD, text
    onnx.save(m, str(path))


def export_model(ckpt: str | Path, out: str | Path | None = None, fmt: str = "torchscript",
                 size: tuple[int, int] | None = None, force: bool = False) -> tuple[Path, dict]:
    """Export a checkpoint's depth net as a standalone file, with its record inside and beside it.

    Args:
        ckpt: a ``kbr train`` checkpoint (``best.pt``, ``last.pt``) or the KBR authors' Lightning ``.ckpt``.
        out: the file to write (default :func:`default_out`); its record goes to :func:`record_path`.
        fmt: ``torchscript`` or ``onnx``.
        size: the input (h, w) to trace at (default: the checkpoint's ``data.size``; 384x640 for the authors').
        force: overwrite an existing file and record.

    Returns:
        (the file written, its record).

    Raises:
        ExportError: no such checkpoint or not one, an existing file without ``force``, ``--out`` the checkpoint,
            an unknown format, ONNX without its exporter, a net the tracer or exporter refuses, or an export that
            differs from the checkpoint's net.
    """
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt}: choose {' or '.join(FORMATS)}")
    ckpt = Path(ckpt)
    out = Path(out) if out is not None else default_out(ckpt, fmt)
    _check_free([out, record_path(out)], ckpt, force)
    model, source, trained = _load(ckpt)
    size = tuple(size) if size is not None else trained
    rec = export_record(model, source, fmt, size)
    x = torch.rand(2, 3, *size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        want = model(x)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".tmp-{os.getpid()}-{out.name}")
    try:
        try:
            if fmt == "torchscript":
                traced = _trace(model, x)
                with torch.no_grad():
                    got = traced(x)
            else:
                _onnx(model, x, tmp)
                got = _onnx_check(tmp, x)
        except ExportError:
            raise
        except Exception as e:  # the tracer or exporter refused the net: one line, not its traceback
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise ExportError(f"{ckpt}: the {fmt} export failed at {size[0]}x{size[1]} ({first})") from None
        diff = float((got - want).abs().max()) if got is not None else None
        if diff is not None and not diff <= TOLERANCE:
            raise ExportError(f"{ckpt}: the exported model differs from the checkpoint's net by {diff:.3g} at "
                              f"{size[0]}x{size[1]} (more than {TOLERANCE:g})")
        rec["max_abs_difference"] = diff
        text = json.dumps(rec, indent=2)
        if fmt == "torchscript":
            with warnings.catch_warnings():  # torch >= 2.9 marks TorchScript deprecated; it saves and loads
                warnings.simplefilter("ignore")
                torch.jit.save(traced, str(tmp), _extra_files={RECORD: text})
        else:
            _onnx_record(tmp, text)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    side = record_path(out)
    side_tmp = side.with_name(f".tmp-{os.getpid()}-{side.name}")
    side_tmp.write_text(text + "\n")
    os.replace(side_tmp, side)
    return out, rec
