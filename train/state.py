"""A run's state and its checkpoints: the :class:`Run`, building it, saving and resuming it.

``last.pt`` is the full training state (nets, optimizer, scheduler, scaler, every rank's RNG states, the
schedule and the loop counters); ``best.pt`` the depth net's weights and the config, what prediction needs.
Both are written by temporary name and rename, so a kill never leaves a half-written checkpoint.
"""

from __future__ import annotations

import math
import os
import random
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from kbr.train.checkpoints import load_checkpoint
from kbr.train.config import Config, ConfigError, DataConfig, OptimConfig, TrainConfig, parse_config
from kbr.train.distributed import all_gather_object, dist_env
from kbr.train.objective import KBRModel
from kbr.train.provenance import data_changes
from kbr.train.schedule import lr_lambda, param_groups

CKPT_FORMAT = 1


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` by temporary name and rename: a kill never leaves a half-written checkpoint."""
    tmp = path.with_name(f".tmp-{path.name}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def rng_state() -> dict:
    """This process's Python, NumPy, torch and CUDA generator states."""
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(s: dict) -> None:
    """Restore generator states saved by :func:`rng_state`."""
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def new_state() -> dict:
    """Fresh loop counters: what a checkpoint holds besides modules, optimisation state and RNG states.

    ``epoch`` counts the epochs completed and ``batch_in_epoch`` the loader batches (micro-batches
    under ``optim.accumulate``) done of the next one, ``step`` the optimizer steps; the 1-based
    epoch users see is :func:`current_epoch`. ``best`` is the lowest score so far and ``best_step`` its step (None
    before the first validation); ``epoch_losses`` the finite step losses of the epoch under way (its score when no
    dataset has val frames), so a run resumed mid-epoch scores the epoch as the run never stopped does.
    """
    return {"step": 0, "epoch": 0, "batch_in_epoch": 0, "best": math.inf, "best_step": None, "skipped": 0,
            "epoch_losses": []}


def current_epoch(state: dict) -> int:
    """The 1-based epoch of the last step taken (0 before the first): what the log, bar and summary show."""
    return state["epoch"] + (1 if state["batch_in_epoch"] else 0)


@dataclass
class Run:
    """One training run: its modules, optimisation state, config sections and loop counters.

    Attributes:
        cfg: the resolved config (saved in every checkpoint).
        model: the depth + pose nets.
        ddp: what a step calls: ``model``, or ``model`` under DDP with several processes.
        optimizer: AdamW over :func:`param_groups`.
        scheduler: warm-up and drop (:func:`lr_lambda`), stepped every step.
        scaler: the fp16 gradient scaler (disabled otherwise).
        device: where the model lives.
        state: the counters of :func:`new_state`.
        total: optimizer steps of the schedule.
        drop_at: the step of the learning-rate drop.
        interrupted: the signal this process was sent (``train.interrupt``), or None.
        stop: some process was interrupted: every process stops after this step (agreed in ``train_step``).
        provenance: what made the run (``train.provenance``): ``data`` (one record per dataset) and ``sessions`` (one
            per ``fit`` call); saved in both checkpoints and ``config.yaml``.
    """

    cfg: Config
    model: KBRModel
    ddp: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    device: torch.device
    state: dict = field(default_factory=new_state)
    total: int = 0
    drop_at: int = 0
    interrupted: str | None = None
    stop: bool = False
    provenance: dict = field(default_factory=dict)

    @property
    def optim(self) -> OptimConfig:
        """The config's ``optim`` section."""
        return self.cfg.optim

    @property
    def data(self) -> DataConfig:
        """The config's ``data`` section."""
        return self.cfg.data

    @property
    def loop(self) -> TrainConfig:
        """The config's ``train`` section."""
        return self.cfg.train


def build_run(cfg: Config, device: torch.device, total: int, drop_at: int,
              model_cls: type[KBRModel] = KBRModel) -> Run:
    """Model, optimizer, schedule and mixed precision for a resolved config (no DDP wrapper yet).

    Args:
        cfg: the resolved config.
        device: where to put the model.
        total: optimizer steps of the run.
        drop_at: the step of the learning-rate drop.
        model_cls: the objective's module (a subclass overrides ``KBRModel.nets``).

    Returns:
        A fresh :class:`Run`.
    """
    oc, tc = cfg.optim, cfg.train
    model = model_cls(cfg.model, cfg.loss).to(device)
    amp = tc.amp if device.type == "cuda" else "none"
    if device.type == "cuda":  # the authors' trainer: matmul 'high' (TF32) and cudnn benchmark
        torch.set_float32_matmul_precision(tc.matmul)
        torch.backends.cudnn.benchmark = tc.cudnn_benchmark
    if amp in ("bf16", "fp16"):
        dtype = torch.bfloat16 if amp == "bf16" else torch.float16
        model.autocast = lambda: torch.autocast("cuda", dtype=dtype)
    scaler = torch.amp.GradScaler("cuda", enabled=amp == "fp16")
    optimizer = torch.optim.AdamW(param_groups(model, oc), lr=oc.lr, weight_decay=oc.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(
        oc.warmup_steps, total, drop_at, oc.drop_gamma, steps_per_epoch=max(1, round(total / max(1, oc.epochs))),
        warmup_epochs=oc.warmup_epochs, warmup_start=oc.warmup_start))
    return Run(cfg, model, model, optimizer, scheduler, scaler, device, total=total, drop_at=drop_at)


def resume_run(run: Run, path: Path) -> None:
    """Restore ``run`` from a :func:`save_run` checkpoint (before the DDP wrapper is made).

    Restores the nets, optimizer, scheduler, scaler, loop counters, this rank's RNG states and the sessions of
    ``provenance`` (``run.provenance["data"]``, this call's data, must be the checkpoint's).

    Raises:
        ConfigError: ``path`` is not a full training state (a ``best.pt``), the data is not the run's
            (``train.provenance.data_changes``), a value of ``optim`` differs from the run's (:func:`optim_changes`),
            or the run's learning-rate schedule differs from ``run``'s (another batch size or number of processes).
    """
    rank = dist_env()[0]
    ck = load_checkpoint(path)  # weights_only=True (train/checkpoints.py)
    if "optimizer" not in ck:
        raise ConfigError(f"{path}: holds weights only, not a training state to resume from")
    record = ck.get("provenance") or {}
    changed = (data_changes(record["data"], run.provenance["data"]) if "data" in record and "data" in run.provenance
               else [])
    if changed:  # a checkpoint from before the record has nothing to compare
        raise ConfigError(f"{path}: resuming on other data ({'; '.join(changed)}): resume with the run's data "
                          f"(resolved.data in {path.parent / 'config.yaml'}), or train on the new data in a new run "
                          f"that starts from these weights: --init {path} --out NEW")
    changed = optim_changes(parse_config(ck["config"], f"{path}: its config"), run.cfg)
    if changed:
        raise ConfigError(f"{path}: resuming with another optimiser or schedule ({'; '.join(changed)}): resume with "
                          f"the run's settings ({path.parent / 'config.yaml'}), or start over with --no-resume")
    was = ck.get("schedule")
    if was is not None and was.get("accumulate", 1) != run.optim.accumulate:
        raise ConfigError(f"{path}: the run accumulates {was.get('accumulate', 1)} batches per step but this "
                          f"config says optim.accumulate={run.optim.accumulate}: resume with the run's settings "
                          f"({path.parent / 'config.yaml'}), or start over with --no-resume")
    if was is not None and (was["total"], was["drop_at"]) != (run.total, run.drop_at):
        raise ConfigError(f"{path}: the run's LR schedule is {was['total']} steps (drop at {was['drop_at']}) but "
                          f"this config makes it {run.total} (drop at {run.drop_at}): resume with the run's "
                          f"settings ({path.parent / 'config.yaml'}), or start over with --no-resume")
    run.model.depth.load_state_dict(ck["model"]["depth"])
    run.model.pose.load_state_dict(ck["model"]["pose"])
    run.optimizer.load_state_dict(ck["optimizer"])
    run.scheduler.load_state_dict(ck["scheduler"])
    run.scaler.load_state_dict(ck["scaler"])
    run.state = {k: ck.get(k, v) for k, v in run.state.items()}  # a counter an older checkpoint lacks: its start
    run.provenance["sessions"] = list(record.get("sessions") or [])
    set_rng_state(ck["rng"][rank] if rank < len(ck["rng"]) else ck["rng"][0])


def optim_changes(was: Config, now: Config) -> list[str]:
    """``optim.KEY: RUN's -> NOW's`` for every optimiser or schedule setting a resume would change.

    A resume restores the optimizer's and scheduler's states, which carry the base learning rates and the schedule,
    so a changed ``optim`` value would be ignored or applied half-way; it is refused instead (``train.max_steps``
    may change: it only says where the run stops).
    """
    a, b = was.optim.model_dump(), now.optim.model_dump()
    return [f"optim.{k}: {a[k]} -> {b[k]}" for k in a if a[k] != b[k]]


def save_run(run: Run, path: Path) -> None:
    """Checkpoint the full training state of ``run`` (``last.pt``); every rank calls it, rank 0 writes.

    The checkpoint holds ``kbr_format``, ``kind`` (``state``), the config, both nets, optimizer, scheduler,
    scaler, every rank's RNG states (gathered), the schedule (``total``, ``drop_at``), the loop counters and
    ``provenance`` (``train.provenance``: the data, and the sessions that trained the run).
    """
    rngs = all_gather_object(rng_state())
    if dist_env()[0] == 0:
        save_checkpoint(path, {"kbr_format": CKPT_FORMAT, "kind": "state", "config": run.cfg.to_dict(),
                               "model": {"depth": run.model.depth.state_dict(), "pose": run.model.pose.state_dict()},
                               "optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(),
                               "scaler": run.scaler.state_dict(), "rng": rngs,
                               "schedule": {"total": run.total, "drop_at": run.drop_at,
                                            "accumulate": run.optim.accumulate},
                               "provenance": run.provenance, **run.state})


def save_weights(run: Run, path: Path, score: float | None = None) -> None:
    """Write what prediction needs (``best.pt``): the depth net's weights and the config (rank 0 only).

    The checkpoint holds ``kbr_format``, ``kind`` (``weights``), the config, ``model`` (``depth`` only), the
    ``step`` and 1-based ``epoch`` it was taken at, its ``score`` and the run's ``provenance`` (the data and the
    sessions so far); ``train.export.load_depth_net`` and
    ``kbr eval predict`` read it like a ``last.pt``. Any rank may call it; no collective is involved.
    """
    if dist_env()[0] == 0:
        save_checkpoint(path, {"kbr_format": CKPT_FORMAT, "kind": "weights", "config": run.cfg.to_dict(),
                               "model": {"depth": run.model.depth.state_dict()}, "step": run.state["step"],
                               "epoch": current_epoch(run.state), "score": score, "provenance": run.provenance})
