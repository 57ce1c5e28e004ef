"""The training loop: plain PyTorch, DDP under ``torchrun``, exact resumption, JSONL log, rich progress.

``fit(cfg, data, out)`` trains from a resolved config. The run directory ``out`` holds ``config.yaml``,
``log.jsonl``, ``last.pt`` (the full training state: every ``train.ckpt_every`` steps, at each epoch end and at
the end) and ``best.pt`` (the depth net's weights and the config only, what prediction needs: at the lowest
validation loss, or the lowest epoch train loss when no dataset has val frames). Calling ``fit`` again on the
same ``out`` resumes from ``last.pt``: model, optimizer, scheduler, scaler, RNG states, epoch, step and the
position inside the epoch.

The learning-rate schedule comes from the config alone (``optim.epochs`` or ``optim.total_steps``);
``train.max_steps`` (``--max-steps``) only stops a run early, so a run stopped and resumed is the run that was
never stopped. Resuming refuses a config that would change the schedule. Epochs are counted 1-based
everywhere (``log.jsonl``, the progress bar, the summary): epoch ``e`` holds steps
``(e - 1) * steps_per_epoch + 1 .. e * steps_per_epoch``.

``fit`` is made of :func:`build_run` (model, optimizer, schedule, mixed precision), :func:`resume_run` (from a
checkpoint), :func:`train_step` (one optimizer step), :func:`end_epoch` (score, best, checkpoints) and
:func:`save_run` (one checkpoint); ``train.distributed`` holds the ``torchrun`` helpers.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from train.augment import AugConfig, apply_batch
from train.checkpoints import init_depth_weights, load_checkpoint
from train.config import ConfigError, DataConfig, ModelConfig, OptimConfig, TrainConfig, check_config, save_config
from train.data import N_PER_EPOCH, DataError, DatasetSpec, SupportDataset, _lookup
from train.distributed import (
    all_gather_object,
    all_reduce_mean,
    all_reduce_min,
    barrier,
    broadcast_object,
    dist_env,
    init_distributed,
    wrap_ddp,
)
from train.loader import build_loader
from train.models import check_encoders, format_param_counts, param_counts
from train.monitor import CollapseMonitor, validation_spread
from train.objective import KBRModel
from train.runlog import RunLog

CKPT_FORMAT = 1


# ----------------------------------------------------------------------------------------------- setup
def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's generators."""
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def aug_config(cfg: dict) -> AugConfig:
    """The augmentations of a resolved config (its ``aug`` section over ``AugConfig``'s defaults)."""
    return AugConfig.from_dict(cfg.get("aug", {}))


def dataset_specs(cfg: dict, data: Sequence[str | Path]) -> list[DatasetSpec]:
    """One :class:`DatasetSpec` per ``--data`` path: its size, images per epoch and support gaps (``data``)."""
    d = DataConfig.from_dict(cfg["data"])
    specs = []
    for path in data:
        path = Path(path)
        size = tuple(_lookup({**d.sizes, "default": d.size}, path.name))  # by name, then prefix (kitti_raw: kitti)
        n = int(_lookup({**N_PER_EPOCH, **d.n_per_epoch}, path.name))
        specs.append(DatasetSpec(path, size=size, n_per_epoch=n, k_max={**{"default": 5}, **d.k_max},
                                 draft=d.jpeg_draft))
    return specs


def build_datasets(cfg: dict, data: Sequence[str | Path], split: str = "train",
                   defer_photometric: bool = False) -> list[SupportDataset]:
    """One :class:`SupportDataset` per ``--data`` path (val: k = 1, no augmentation; absent splits dropped).

    ``defer_photometric`` (train only): the samples carry their photometric draws for the training device.
    """
    d = DataConfig.from_dict(cfg["data"])
    learn_K = ModelConfig.from_dict(cfg["model"]).pose.learn_K
    out = []
    for spec in dataset_specs(cfg, data):
        if split == "train":
            out.append(SupportDataset(spec, "train", aug_config(cfg), fixed_supp=d.fixed_supp, require_K=not learn_K,
                                      max_retries=d.max_retries, defer_photometric=defer_photometric))
        else:
            try:
                out.append(SupportDataset(spec, split, AugConfig.off(), fixed_supp=True, require_K=not learn_K))
            except DataError:
                continue
    return out


def lr_lambda(warmup: int, total: int, drop_at: int, gamma: float, steps_per_epoch: int = 1,
              warmup_epochs: float = 0.0, warmup_start: float = 0.0) -> Callable[[int], float]:
    """The learning-rate factor of each optimizer step: warm-up, then x``gamma`` from step ``drop_at`` on.

    Args:
        warmup: linear warm-up over this many steps (used when `warmup_epochs` is 0).
        total: steps of the schedule.
        drop_at: the step of the drop.
        gamma: the drop's factor.
        steps_per_epoch: optimizer steps in one epoch (for the epoch warm-up).
        warmup_epochs: epoch-level warm-up as the authors' ``LinearLR`` (cfg/kbr/default.yaml): the factor is
            ``warmup_start + (1 - warmup_start) * min(e, warmup_epochs) / warmup_epochs`` in epoch e.
        warmup_start: the epoch warm-up's first factor.
    """
    def f(step: int) -> float:
        if warmup_epochs > 0:
            e = min(step // max(1, steps_per_epoch), warmup_epochs)
            w = warmup_start + (1.0 - warmup_start) * e / warmup_epochs
        else:
            w = min(1.0, (step + 1) / max(1, warmup))
        return w * (gamma if step >= drop_at else 1.0)
    return f


def param_groups(model: KBRModel, optim: OptimConfig) -> list[dict]:
    """AdamW parameter groups: the depth encoder (at ``lr * encoder_lr_mult``) and the rest (at ``lr``).

    With ``optim.no_decay_norm_bias`` each group is split once more: biases and 1-D parameters (norm weights)
    get no weight decay, timm's ``param_groups_weight_decay`` rule.
    """
    enc = {id(p) for p in model.depth.encoder.parameters()}
    groups: dict[tuple[str, bool], list] = {}
    for name, p in model.named_parameters():
        part = "depth_encoder" if id(p) in enc else "rest"
        no_decay = optim.no_decay_norm_bias and (p.ndim <= 1 or name.endswith(".bias"))
        groups.setdefault((part, no_decay), []).append(p)
    out = []
    for (part, no_decay), params in sorted(groups.items()):
        group = {"params": params, "lr": optim.lr * (optim.encoder_lr_mult if part == "depth_encoder" else 1.0),
                 "name": part + ("_no_decay" if no_decay else "")}
        if no_decay:
            group["weight_decay"] = 0.0
        out.append(group)
    return out


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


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


def val_names(datasets: Sequence[SupportDataset]) -> list[str]:
    """The val sets' names for ``val_loss/<name>``: the dataset folders' (``#2``, ``#3`` on repeats)."""
    names: list[str] = []
    for ds in datasets:
        name, i = ds.spec.name, 2
        while name in names:
            name, i = f"{ds.spec.name}#{i}", i + 1
        names.append(name)
    return names


@torch.no_grad()
def validate_datasets(model: KBRModel, datasets: list[SupportDataset], data: DataConfig,
                      device: torch.device, spreads: dict[str, float] | None = None) -> dict[str, float]:
    """Mean loss of each val set (k = 1, no augmentation) over a fixed sample spread over all its videos.

    Each set contributes ``data.val_batches * data.batch_size`` targets (all when it has fewer) drawn by
    ``SupportDataset.spread`` with seed ``data.val_seed``: the same frames at every validation of every run,
    from every video (the first sorted frames would be one video's).

    Args:
        model: the model.
        datasets: the val sets.
        data: ``batch_size``, ``val_batches``, ``val_seed``.
        device: where the model is.
        spreads: if given, filled with each set's ``train.monitor.validation_spread`` of its first batch (the
            collapse check, on the images already loaded).

    Returns:
        {name: mean loss over its targets} (see :func:`val_names`).
    """
    was = model.training
    model.eval()
    out = {}
    bs = data.batch_size
    g = torch.get_rng_state()
    torch.manual_seed(0)  # the automask's tie-breaking noise: same for every validation
    for name, ds in zip(val_names(datasets), datasets):
        idx = ds.spread(bs * data.val_batches, data.val_seed)
        total = 0.0
        for start in range(0, len(idx), bs):
            items = [ds[(int(i), int(i))] for i in idx[start:start + bs]]
            batch = _to({k: torch.stack([it[k] for it in items]) for k in ("imgs", "aug", "K")}, device)
            loss, _ = model(batch)
            total += float(loss) * len(items)
            if spreads is not None and start == 0:
                dc = model.model_cfg.depth
                spreads[name] = validation_spread(model.depth, batch["aug"][:, 0], dc.min_depth, dc.max_depth)
        out[name] = total / max(1, len(idx))
    torch.set_rng_state(g)
    model.train(was)
    return out


def validate(model: KBRModel, datasets: list[SupportDataset], data: DataConfig, device: torch.device) -> float | None:
    """The validation score: the mean over val sets of :func:`validate_datasets` (None without val sets)."""
    per = validate_datasets(model, datasets, data, device) if datasets else {}
    return float(np.mean(list(per.values()))) if per else None


# ----------------------------------------------------------------------------------------------- run
def new_state() -> dict:
    """Fresh loop counters: what a checkpoint holds besides modules, optimisation state and RNG states.

    ``epoch`` counts the epochs completed and ``batch_in_epoch`` the loader batches (micro-batches
    under ``optim.accumulate``) done of the next one, ``step`` the optimizer steps; the 1-based
    epoch users see is :func:`current_epoch`.
    """
    return {"step": 0, "epoch": 0, "batch_in_epoch": 0, "best": math.inf, "skipped": 0}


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
        optim: ``cfg``'s ``optim`` section.
        data: ``cfg``'s ``data`` section.
        loop: ``cfg``'s ``train`` section.
        state: the counters of :func:`new_state`.
        total: optimizer steps of the schedule.
        drop_at: the step of the learning-rate drop.
    """

    cfg: dict
    model: KBRModel
    ddp: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    device: torch.device
    optim: OptimConfig
    data: DataConfig
    loop: TrainConfig
    state: dict = field(default_factory=new_state)
    total: int = 0
    drop_at: int = 0


def build_run(cfg: dict, device: torch.device, total: int, drop_at: int) -> Run:
    """Model, optimizer, schedule and mixed precision for a resolved config (no DDP wrapper yet).

    Args:
        cfg: the resolved config.
        device: where to put the model.
        total: optimizer steps of the run.
        drop_at: the step of the learning-rate drop.

    Returns:
        A fresh :class:`Run`.
    """
    oc, tc = OptimConfig.from_dict(cfg["optim"]), TrainConfig.from_dict(cfg.get("train"))
    model = KBRModel(cfg).to(device)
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
    return Run(cfg, model, model, optimizer, scheduler, scaler, device, oc, DataConfig.from_dict(cfg["data"]), tc,
               total=total, drop_at=drop_at)


def resume_run(run: Run, path: Path) -> None:
    """Restore ``run`` from a :func:`save_run` checkpoint (before the DDP wrapper is made).

    Restores the nets, optimizer, scheduler, scaler, loop counters and this rank's RNG states.

    Raises:
        ConfigError: ``path`` is not a full training state (a ``best.pt``), or the run's learning-rate schedule
            differs from ``run``'s (another ``optim.epochs``/``total_steps``/``drop_epoch``, batch size or
            number of processes).
    """
    rank = dist_env()[0]
    ck = load_checkpoint(path)  # weights_only=True (train/checkpoints.py)
    if "optimizer" not in ck:
        raise ConfigError(f"{path}: holds weights only, not a training state to resume from")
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
    run.state = {k: ck[k] for k in run.state}
    set_rng_state(ck["rng"][rank] if rank < len(ck["rng"]) else ck["rng"][0])


def save_run(run: Run, path: Path) -> None:
    """Checkpoint the full training state of ``run`` (``last.pt``); every rank calls it, rank 0 writes.

    The checkpoint holds ``kbr_format``, ``kind`` (``state``), the config, both nets, optimizer, scheduler,
    scaler, every rank's RNG states (gathered), the schedule (``total``, ``drop_at``) and the loop counters.
    """
    rngs = all_gather_object(rng_state())
    if dist_env()[0] == 0:
        save_checkpoint(path, {"kbr_format": CKPT_FORMAT, "kind": "state", "config": run.cfg,
                               "model": {"depth": run.model.depth.state_dict(), "pose": run.model.pose.state_dict()},
                               "optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(),
                               "scaler": run.scaler.state_dict(), "rng": rngs,
                               "schedule": {"total": run.total, "drop_at": run.drop_at,
                                            "accumulate": run.optim.accumulate}, **run.state})


def save_weights(run: Run, path: Path, score: float | None = None) -> None:
    """Write what prediction needs (``best.pt``): the depth net's weights and the config (rank 0 only).

    The checkpoint holds ``kbr_format``, ``kind`` (``weights``), the config, ``model`` (``depth`` only), the
    ``step`` and 1-based ``epoch`` it was taken at and its ``score``; ``train.export.load_depth_net`` and
    ``kbr eval predict`` read it like a ``last.pt``. Any rank may call it; no collective is involved.
    """
    if dist_env()[0] == 0:
        save_checkpoint(path, {"kbr_format": CKPT_FORMAT, "kind": "weights", "config": run.cfg,
                               "model": {"depth": run.model.depth.state_dict()}, "step": run.state["step"],
                               "epoch": current_epoch(run.state), "score": score})


def train_step(run: Run, batches: dict | Sequence[dict]) -> tuple[float, dict]:
    """One optimizer step on ``optim.accumulate`` micro-batches (already on the device), or on one batch.

    Gradient accumulation as PyTorch Lightning's ``accumulate_grad_batches`` (the authors' 2,
    cfg/kbr/default.yaml): each micro-batch's loss is divided by ``optim.accumulate`` and back-propagated at
    once (so only one graph is alive), the gradients add up, and the optimizer steps once. Under DDP the
    gradients are all-reduced only on the last micro-batch (``no_sync`` before it). At an epoch's end fewer
    micro-batches may be left; they still make a step, with the same divisor (as Lightning).

    A loss that is not finite on any process is never trained on: the step is skipped and counted in
    ``state["skipped"]``; the scheduler and the counters advance either way.

    Args:
        run: the run.
        batches: the micro-batches of this step (``imgs``, ``aug`` and ``K`` each), or one batch.

    Returns:
        (the loss averaged over micro-batches and processes, the objective's stats averaged over micro-batches).
    """
    batches = [batches] if isinstance(batches, dict) else list(batches)
    run.optimizer.zero_grad(set_to_none=True)
    losses, stats_all = [], []
    for i, batch in enumerate(batches):
        last = i == len(batches) - 1
        sync = contextlib.nullcontext() if last or not hasattr(run.ddp, "no_sync") else run.ddp.no_sync()
        with sync:
            loss, stats = run.ddp(batch)
            run.scaler.scale(loss / run.optim.accumulate).backward()  # a bad step's gradients are never used
        losses.append(loss.detach().float())
        stats_all.append(stats)
    finite = all_reduce_min(torch.isfinite(torch.stack(losses)).all().float()).item() >= 1  # one sync per step
    if not finite:
        run.state["skipped"] += 1
    else:
        if run.optim.grad_clip:
            run.scaler.unscale_(run.optimizer)
            torch.nn.utils.clip_grad_norm_(run.model.parameters(), run.optim.grad_clip)
        run.scaler.step(run.optimizer)
        run.scaler.update()
    run.scheduler.step()
    run.state["step"] += 1
    run.state["batch_in_epoch"] += len(batches)
    stats = {k: float(np.mean([s[k] for s in stats_all if k in s])) for k in stats_all[0]}
    return float(all_reduce_mean(torch.stack(losses).mean().clone())), stats


def end_epoch(run: Run, val_sets: list[SupportDataset], epoch_losses: list[float], epoch_done: bool,
              log: RunLog, out: Path, monitor: CollapseMonitor | None = None) -> None:
    """Score the epoch (or the run's end), move to the next epoch when it is done, checkpoint.

    The score is the validation loss (rank 0), or the mean train loss of the epoch without val frames. It is
    logged with the epoch's 1-based number; ``out/last.pt`` is written, and ``out/best.pt`` (weights only)
    too when the score is the best so far. With a ``monitor`` and val sets, the record also holds
    ``val_disp_spread`` (the smallest ``train.monitor.validation_spread`` over the val sets' first batches) and
    a collapsed depth net is warned about.

    Args:
        run: the run.
        val_sets: rank 0's validation sets (empty elsewhere).
        epoch_losses: this epoch's finite step losses.
        epoch_done: the epoch's batches are all done (else the run ends mid-epoch).
        log: the run's log.
        out: the run directory.
        monitor: the run's collapse monitor (issue 16), or None.
    """
    is_main = dist_env()[0] == 0
    spreads: dict[str, float] | None = {} if monitor is not None else None
    per = validate_datasets(run.model, val_sets, run.data, run.device, spreads) if is_main and val_sets else {}
    score = float(np.mean(list(per.values()))) if per else None  # each val set weighs the same
    if score is None and epoch_losses:
        score = float(np.mean(epoch_losses))
    spread = min(spreads.values()) if spreads else None
    if score is not None:
        log.write({"step": run.state["step"], "epoch": current_epoch(run.state), "val_loss": score,
                   **{f"val_loss/{k}": v for k, v in per.items()},
                   **({"val_disp_spread": spread} if spread is not None else {})})
    if monitor is not None:
        log.warn(monitor.validation(run.state["step"], spread), current_epoch(run.state))
    if epoch_done:
        run.state["epoch"] += 1
        run.state["batch_in_epoch"] = 0
    better = broadcast_object(is_main and score is not None and score < run.state["best"])
    if better:
        run.state["best"] = score
    save_run(run, out / "last.pt")
    if better:
        save_weights(run, out / "best.pt", run.state["best"])


# ----------------------------------------------------------------------------------------------- fit
def fit(cfg: dict, data: Sequence[str | Path], out: str | Path, device: str = "auto", max_steps: int | None = None,
        resume: bool = True, progress: bool = True, on_step: Callable[[int, dict], None] | None = None,
        init: str | Path | None = None) -> dict:
    """Train from a resolved config.

    Args:
        cfg: resolved config (see ``train/configs/kbr.yaml``).
        data: curated dataset folders ``DIR/<dataset>``.
        out: run directory.
        device: ``cpu``, ``cuda`` or ``auto``.
        max_steps: stop after this many optimizer steps, or at the schedule's end when sooner (overrides
            ``train.max_steps``); the schedule never depends on it.
        resume: continue from ``out/last.pt`` when present.
        progress: show a rich progress bar (rank 0).
        on_step: ``on_step(step, record)`` after every step (tests use it to simulate a kill).
        init: start the depth net from this checkpoint's depth-net weights (ours or the KBR authors' Lightning
            ``.ckpt``; ``train.checkpoints.init_depth_weights``); the pose net and the optimizer start fresh. A run
            that resumes from ``out/last.pt`` ignores it.

    Returns:
        Summary: steps, epoch (1-based, of the last step) and epochs (of the schedule), skipped steps, last and
        best losses, seconds, ``already_finished`` (the resumed run had nothing left to do: no step was taken)
        and ``total_steps`` (the schedule's).

    Raises:
        ConfigError: a config that breaks the schema, an unknown timm encoder (both checked before anything
            is built), an epoch without a batch, a resume that would change the schedule, or an ``init``
            checkpoint that is unreadable, unsafe or of another architecture.
        DataError: a dataset that cannot be trained on.
    """
    rank, world, _ = dist_env()
    out = Path(out)
    if max_steps is not None:
        cfg = {**cfg, "train": {**cfg.get("train", {}), "max_steps": int(max_steps)}}
    check_config(cfg)
    check_encoders(ModelConfig.from_dict(cfg["model"]))
    dev = init_distributed(device)
    tc, dc = TrainConfig.from_dict(cfg.get("train")), DataConfig.from_dict(cfg["data"])
    seed = int(cfg.get("seed", 0))
    seed_everything(seed)
    is_main = rank == 0

    ac = aug_config(cfg)
    # photometric augmentation per batch on the device: loader workers then only decode and crop
    defer = ac.photometric_on == "device" or (ac.photometric_on == "auto" and dev.type == "cuda")
    train_sets = build_datasets(cfg, data, "train", defer_photometric=defer)
    val_sets = build_datasets(cfg, data, "val") if is_main else []
    n_per = [s.spec.n_per_epoch for s in train_sets]
    loader = build_loader(train_sets, n_per, dc.batch_size, dc.workers, ac, seed, rank, world,
                          pin_memory=dev.type == "cuda")
    batches_per_epoch = len(loader.batch_sampler)
    if batches_per_epoch == 0:
        raise ConfigError(f"an epoch has no batch: n_per_epoch {n_per} with batch_size {dc.batch_size} x "
                          f"{world} processes")
    oc = OptimConfig.from_dict(cfg["optim"])
    accumulate = oc.accumulate
    steps_per_epoch = math.ceil(batches_per_epoch / accumulate)  # optimizer steps (Lightning also steps on a rest)
    total, drop_at = oc.schedule(steps_per_epoch)
    stop = min(tc.max_steps or total, total)
    epochs = math.ceil(total / steps_per_epoch)

    run = build_run(cfg, dev, total, drop_at)
    if is_main:  # the size of each net and its parts (train/models.py: param_counts)
        print(format_param_counts(param_counts(run.model.depth, run.model.pose)), flush=True)
    last = out / "last.pt"
    resumed = resume and last.is_file()
    if resumed:
        resume_run(run, last)
    elif init is not None:
        try:
            kind = init_depth_weights(run.model.depth, init, cfg["model"]["depth"])
        except (FileNotFoundError, ValueError) as e:
            raise ConfigError(str(e)) from None
        if is_main:
            print(f"init: depth net from {init} ({kind} checkpoint); pose net and optimizer fresh", flush=True)
    summary = {"steps": run.state["step"], "epoch": current_epoch(run.state), "epochs": epochs,
               "skipped": run.state["skipped"], "loss": float("nan"), "best": run.state["best"], "resumed": resumed,
               "seconds": 0.0, "samples_per_s": 0.0, "world_size": world, "total_steps": total,
               "already_finished": resumed and run.state["step"] >= stop}
    if summary["already_finished"]:  # nothing to do: leave config.yaml, log.jsonl and the checkpoints alone
        return summary
    run.ddp = wrap_ddp(run.model, dev)
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_config({**cfg, "resolved": {"data": [str(p) for p in data], "device": str(dev), "world_size": world,
                                         "total_steps": total, "drop_at": drop_at, "stop_at": stop,
                                         "steps_per_epoch": steps_per_epoch, "batches_per_epoch": batches_per_epoch,
                                         "accumulate": accumulate, "epochs": epochs}}, out / "config.yaml")
    log = RunLog(out / "log.jsonl" if is_main else None, stop, run.state["step"], progress and is_main, epochs,
                 tb=out / "tb" if is_main and tc.tensorboard else None)
    t0 = time.perf_counter()
    epoch_losses, last_loss, rate = [], float("nan"), 0.0
    monitor = CollapseMonitor()  # a collapsed depth net still lowers the loss: say so in the log and summary
    run.model.train()
    try:
        while run.state["step"] < stop:
            loader.batch_sampler.set_epoch(run.state["epoch"], run.state["batch_in_epoch"])
            loader.generator = torch.Generator().manual_seed(seed * 1000 + run.state["epoch"])
            tick = time.perf_counter()
            micro: list[dict] = []
            wait, since = 0.0, tick  # seconds of this step spent waiting for the loader; since the last batch
            left = batches_per_epoch - run.state["batch_in_epoch"]  # micro-batches this epoch still has
            for batch in loader:
                wait += time.perf_counter() - since
                micro.append(apply_batch(_to(batch, dev)))
                left -= 1
                if len(micro) < accumulate and left > 0:
                    since = time.perf_counter()
                    continue
                panel_step = is_main and log.tb is not None and tc.tb_images_every > 0 and (
                    (run.state["step"] + 1) % tc.tb_images_every == 0 or run.state["step"] == 0)
                run.model.capture = {} if panel_step else None
                last_loss, stats = train_step(run, micro)
                capture, run.model.capture = run.model.capture, None
                if math.isfinite(last_loss):
                    epoch_losses.append(last_loss)
                now = time.perf_counter()
                rate = sum(b["imgs"].shape[0] for b in micro) * world / max(now - tick, 1e-9)
                rec = {"step": run.state["step"], "epoch": current_epoch(run.state), "loss": last_loss, **stats,
                       "lr": run.scheduler.get_last_lr()[-1], "samples_per_s": rate,
                       "data_wait": wait / max(now - tick, 1e-9), "skipped": run.state["skipped"],
                       "hw": list(micro[-1]["imgs"].shape[-2:]), "time_s": now - t0}
                tick, micro, wait = now, [], 0.0
                log.step(rec, tc.log_every)
                log.image(run.state["step"], capture)
                log.warn(monitor.train_step(run.state["step"], stats.get("automask")), current_epoch(run.state))
                if run.state["step"] % tc.ckpt_every == 0:
                    save_run(run, last)
                if on_step is not None:
                    on_step(run.state["step"], rec)
                if run.state["step"] >= stop:
                    break
                since = time.perf_counter()  # logging and checkpoints are not loader waits
            epoch_done = run.state["batch_in_epoch"] >= batches_per_epoch
            if epoch_done or run.state["step"] >= stop:
                end_epoch(run, val_sets, epoch_losses, epoch_done, log, out, monitor)
                if epoch_done:
                    epoch_losses = []
    finally:
        log.close()
    summary.update(steps=run.state["step"], epoch=current_epoch(run.state), skipped=run.state["skipped"],
                   loss=last_loss, best=run.state["best"], seconds=time.perf_counter() - t0, samples_per_s=rate,
                   warnings=monitor.summary())
    barrier()
    return summary
