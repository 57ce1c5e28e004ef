"""Rank 0's record of a run: ``log.jsonl``, the progress bar and TensorBoard (``RUN/tb/``).

``log.jsonl`` holds every logged step and validation record as JSON lines (what tests and scripts read).
TensorBoard gets the same numbers as scalars (``train/<key>``: each loss term, ``lr``, the learned
``fx fy cx cy`` as shares of the image size, ``samples_per_s`` and ``data_wait``, the share of step time spent
waiting for the loader; ``val/<dataset>`` and ``val/loss``), and every ``train.tb_images_every`` steps an image
panel of the first sample: target, colourised disparity, the first support warped to the target, and the
automask (white where a warp won). The authors log through PyTorch Lightning's TensorBoard logger; watch with
``tensorboard --logdir runs/``. Without the ``tensorboard`` package training runs and says once that TensorBoard
logging is off.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

NOT_SCALARS = ("step", "epoch", "time_s", "hw")
_ANCHORS = torch.tensor([  # a perceptual dark-to-bright ramp (near: bright), for disparity
    [0.0, 0.0, 0.02], [0.23, 0.06, 0.44], [0.55, 0.16, 0.51], [0.87, 0.32, 0.38], [0.99, 0.64, 0.36],
    [0.99, 0.99, 0.75]])


def tensorboard_writer(folder: Path):
    """A ``SummaryWriter`` on ``folder``, or None (said once on stderr) when TensorBoard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch's writer needs the tensorboard package (in the `train` extra)
        print("TensorBoard logging is off: the tensorboard package is not installed (pip install tensorboard, "
              "or kbr[train]); log.jsonl is written as always", file=sys.stderr, flush=True)
        return None
    return SummaryWriter(str(folder))


def colourise(disp: torch.Tensor) -> torch.Tensor:
    """(1, H, W) disparity -> (3, H, W) colours in [0, 1], normalised between its 5th and 95th percentiles."""
    d = disp.float().flatten()
    lo, hi = torch.quantile(d, 0.05), torch.quantile(d, 0.95)
    x = ((disp[0].float() - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1) * (len(_ANCHORS) - 1)
    i = x.floor().long().clamp(max=len(_ANCHORS) - 2)
    t = (x - i).unsqueeze(0)
    return _ANCHORS[i].permute(2, 0, 1) * (1 - t) + _ANCHORS[i + 1].permute(2, 0, 1) * t


LABEL_H = 16  # pixels of a tile's caption strip
MIN_TILE_W = 320  # tiles are enlarged (nearest neighbour) to at least this width, so a 64x96 run stays readable
PANEL_LABELS = ("target", "disparity (near: bright; its own 5-95 %)", "first support warped to the target",
                "automask (white: the warp won)")


def label_strip(text: str, width: int) -> torch.Tensor:
    """A (3, LABEL_H, width) caption: white ``text`` on black."""
    from PIL import Image, ImageDraw

    im = Image.new("RGB", (width, LABEL_H))
    ImageDraw.Draw(im).text((3, 2), text, fill=(255, 255, 255))
    return torch.from_numpy(np.asarray(im).copy()).permute(2, 0, 1).float() / 255


def panel(capture: dict) -> torch.Tensor:
    """The 2x2 image in [0, 1], each tile captioned: target | disparity over warped support | automask.

    Tiles are enlarged by a whole factor (nearest neighbour) to at least ``MIN_TILE_W`` wide: (3, 2 (LABEL_H + sH),
    2 sW) for views of H x W.
    """
    tiles = [capture["target"].float(), colourise(capture["disp"]), capture["warped"].float(),
             capture["automask"].float().expand(3, -1, -1)]
    h, w = tiles[0].shape[-2:]
    s = max(1, math.ceil(MIN_TILE_W / w))
    big = [F.interpolate(t[None], scale_factor=s, mode="nearest")[0] if s > 1 else t for t in tiles]
    cells = [torch.cat([label_strip(text, s * w), t], 1) for t, text in zip(big, PANEL_LABELS)]
    return torch.cat([torch.cat(cells[:2], 2), torch.cat(cells[2:], 2)], 1).clamp(0, 1)


def _clock(seconds: float) -> str:
    s = int(round(max(seconds, 0)))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class RunLog:
    """Rank 0's ``log.jsonl``, progress bar and TensorBoard writer (no path, no progress: all no-ops).

    With ``progress`` on a terminal it shows a rich progress bar; when stdout is not a terminal (a log file, a
    pipe, SLURM's output) it prints one plain line every ``every`` steps instead (:meth:`step`): the step, epoch,
    loss, samples/s and the time left.

    Args:
        path: the JSONL file (appended to), or None.
        total: steps of the run (for the progress bar).
        done: steps already done (for the progress bar).
        progress: show progress (a bar on a terminal, plain lines otherwise).
        epochs: epochs of the schedule (the bar shows ``epoch e/epochs``).
        tb: the TensorBoard folder (``RUN/tb``), or None for no TensorBoard.
        terminal: whether stdout is a terminal (None: ask it).
    """

    def __init__(self, path: Path | None, total: int, done: int, progress: bool, epochs: int = 0,
                 tb: Path | None = None, terminal: bool | None = None):
        self.epochs, self.total, self.done = epochs, total, done
        self.file = open(path, "a") if path is not None else None
        self.tb = tensorboard_writer(tb) if tb is not None else None
        self.bar = self.task = None
        self.lines = progress and not (sys.stdout.isatty() if terminal is None else terminal)
        self.t0 = time.monotonic()
        if progress and not self.lines:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[info]}"), TimeRemainingColumn(), transient=False)
            self.task = self.bar.add_task("train", total=total, completed=done, info="")
            self.bar.start()

    def write(self, rec: dict) -> None:
        """Append one JSON record; a validation record's numbers also go to TensorBoard (``val/...``)."""
        if self.file is not None:
            self.file.write(json.dumps(rec) + "\n")
            self.file.flush()
        if self.tb is not None and "val_loss" in rec:
            for key, value in rec.items():
                if key.startswith("val_") and isinstance(value, (int, float)) and math.isfinite(value):
                    name = key.removeprefix("val_loss/").removeprefix("val_")
                    self.tb.add_scalar("val/loss" if key == "val_loss" else f"val/{name}", value, rec["step"])

    def warn(self, warning: dict | None, epoch: int) -> None:
        """Record a ``train.monitor`` warning (with its epoch) and print it to stderr; None is a no-op."""
        if warning is None or (self.file is None and self.bar is None):
            return
        self.write({**warning, "epoch": epoch})
        if self.tb is not None:
            self.tb.add_text("warnings", warning["message"], warning.get("step", 0))
        print(f"warning: {warning['message']}", file=sys.stderr, flush=True)

    def step(self, rec: dict, every: int) -> None:
        """Log a step's record (the first and every ``every``-th) and advance the progress bar."""
        if rec["step"] % every == 0 or rec["step"] == 1:
            self.write(rec)
            if self.tb is not None:
                for key, value in rec.items():
                    if key not in NOT_SCALARS and isinstance(value, (int, float)) and math.isfinite(value):
                        self.tb.add_scalar(f"train/{key}", value, rec["step"])
        if self.lines and (rec["step"] % every == 0 or rec["step"] in (1, self.total)):
            print(self.progress_line(rec), flush=True)
        if self.bar is not None:
            self.bar.update(self.task, completed=rec["step"],
                            info=f"epoch {rec['epoch']}/{self.epochs} loss {rec['loss']:.4f} "
                                 f"{rec['samples_per_s']:.1f} samples/s")

    def progress_line(self, rec: dict) -> str:
        """``step 20/300 (epoch 1/6): loss 0.1234, 8.1 samples/s, 0:04:10 left``, the time left from this run's pace."""
        done = rec["step"] - self.done
        left = (self.total - rec["step"]) * (time.monotonic() - self.t0) / max(done, 1)
        return (f"step {rec['step']}/{self.total} (epoch {rec['epoch']}/{self.epochs}): loss {rec['loss']:.4f}, "
                f"{rec['samples_per_s']:.1f} samples/s, {_clock(left)} left")

    def validation(self, step: int, epoch: int, score: float, per: dict[str, float], saved: Path | None,
                   best: float, best_step: int | None) -> None:
        """Print a validation's score on rank 0 (its record is :meth:`write`'s), and where the best one is.

        ``validation at step 4 (epoch 1/6): val_loss 0.0490 (corridor 0.0490); the best so far: saved RUN/best.pt``,
        or ``...; the best is 0.0350 at step 8``; without val frames the score is the epoch's mean train loss, and
        the line says so.

        Args:
            step: the step validated.
            epoch: its 1-based epoch.
            score: the validation loss (the mean over val sets), or the epoch's mean train loss when ``per`` is empty.
            per: each val set's loss.
            saved: the ``best.pt`` this score was saved to, or None when it is not the best.
            best: the best score so far.
            best_step: its step.
        """
        if self.file is None:
            return
        what = (f"val_loss {score:.4f} ({', '.join(f'{k} {v:.4f}' for k, v in per.items())})" if per else
                f"no val frames: the epoch's mean train loss {score:.4f}")
        where = (f"the best so far: saved {saved}" if saved is not None else
                 f"the best is {best:.4f} at step {best_step}")
        print(f"validation at step {step} (epoch {epoch}/{self.epochs}): {what}; {where}", flush=True)

    def image(self, step: int, capture: dict | None) -> None:
        """Write the panel of a captured forward pass (`panel`); None or no TensorBoard is a no-op."""
        if self.tb is not None and capture:
            self.tb.add_image("panel", panel(capture), step)

    def close(self) -> None:
        """Stop the progress bar, close the file and flush TensorBoard."""
        if self.bar is not None:
            self.bar.stop()
        if self.file is not None:
            self.file.close()
        if self.tb is not None:
            self.tb.close()
