"""The training loop: plain PyTorch, DDP under ``torchrun``, exact resumption, JSONL log, rich progress.

``fit(cfg, data, out)`` trains from a resolved config. The run directory ``out`` holds ``config.yaml``,
``log.jsonl``, ``last.pt`` (the full training state: every ``train.ckpt_every`` steps, at each epoch end and at
the end) and ``best.pt`` (the depth net's weights and the config only, what prediction needs: at the lowest
validation loss, or the lowest epoch train loss when no dataset has val frames). Calling ``fit`` again on the
same ``out`` resumes from ``last.pt``: model, optimizer, scheduler, scaler, RNG states, epoch, step and the
position inside the epoch; on the run's data only (``train.provenance``: what made the run, in ``config.yaml``
and both checkpoints).

The learning-rate schedule comes from the config alone (``optim.epochs`` or ``optim.total_steps``);
``train.max_steps`` (``--max-steps``) only stops a run early, so a run stopped and resumed is the run that was
never stopped. Validation points are the schedule's too: each epoch's end and the schedule's end; a stop anywhere
else writes ``last.pt`` only, so a run trained in chunks keeps the ``best.pt`` of the straight run. Resuming
refuses a config that would change the schedule. Epochs are counted 1-based
everywhere (``log.jsonl``, the progress bar, the summary): epoch ``e`` holds steps
``(e - 1) * steps_per_epoch + 1 .. e * steps_per_epoch``.

``fit`` is made of :func:`build_run` (model, optimizer, schedule, mixed precision), :func:`resume_run` (from a
checkpoint), :func:`train_step` (one optimizer step), :func:`end_epoch` (score, best, checkpoints) and
:func:`save_run` (one checkpoint). The run state and checkpoint I/O are ``train.state``, the optimiser and schedule
``train.schedule``, validation ``train.validation``, the datasets and loader ``train.loader``, the ``torchrun``
helpers ``train.distributed``.
"""

from __future__ import annotations

import contextlib
import math
import random
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from kbr.train.augment import apply_batch
from kbr.train.config import Config, ConfigError, save_config
from kbr.train.data import SupportDataset
from kbr.train.distributed import (
    all_reduce_mean,
    all_reduce_min,
    barrier,
    broadcast_object,
    dist_env,
    init_distributed,
    wrap_ddp,
)
from kbr.train.interrupt import stop_on_signals
from kbr.train.loader import build_datasets, build_loader, mixing
from kbr.train.models.encoders import check_encoders
from kbr.train.models.factory import format_param_counts, param_counts
from kbr.train.monitor import CollapseMonitor
from kbr.train.objective import KBRModel
from kbr.train.provenance import data_records, session_record
from kbr.train.runlog import RunLog
from kbr.train.schedule import describe_schedule
from kbr.train.start import apply_start, collapse_hint, plan_start
from kbr.train.state import Run, build_run, current_epoch, resume_run, save_run, save_weights
from kbr.train.validation import to_device, validate_datasets


# ----------------------------------------------------------------------------------------------- setup
def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's generators."""
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def train_step(run: Run, batches: dict | Sequence[dict]) -> tuple[float, dict]:
    """One optimizer step on ``optim.accumulate`` micro-batches (already on the device), or on one batch.

    Gradient accumulation as PyTorch Lightning's ``accumulate_grad_batches`` (the authors' 2,
    cfg/kbr/default.yaml): each micro-batch's loss is divided by ``optim.accumulate`` and back-propagated at
    once (so only one graph is alive), the gradients add up, and the optimizer steps once. Under DDP the
    gradients are all-reduced only on the last micro-batch (``no_sync`` before it). At an epoch's end fewer
    micro-batches may be left; they still make a step, with the same divisor (as Lightning).

    A loss that is not finite on any process is never trained on: the step is skipped and counted in
    ``state["skipped"]``; the scheduler and the counters advance either way. The same collective tells every
    process whether one of them was interrupted (``run.stop``).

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
    ok = torch.isfinite(torch.stack(losses)).all().float()
    go = torch.ones_like(ok) * (run.interrupted is None)
    flags = all_reduce_min(torch.stack([ok, go])).tolist()  # one sync per step: finite everywhere, nobody stopped
    finite, run.stop = flags[0] >= 1, flags[1] < 1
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


def end_epoch(run: Run, val_sets: list[SupportDataset], epoch_done: bool, log: RunLog, out: Path,
              monitor: CollapseMonitor | None = None) -> None:
    """Score the epoch (or the schedule's end), move to the next epoch when it is done, checkpoint.

    The score is the validation loss (rank 0), or the mean train loss of the epoch (``run.state["epoch_losses"]``)
    without val frames. It is logged with the epoch's 1-based number and printed; ``out/last.pt`` is written, and
    ``out/best.pt`` (weights only) too when the score is the best so far. With a ``monitor`` and val sets, the record
    also holds ``val_disp_spread`` (the smallest ``train.monitor.validation_spread`` over the val sets' first
    batches) and a collapsed depth net is warned about.

    Args:
        run: the run.
        val_sets: rank 0's validation sets (empty elsewhere).
        epoch_done: the epoch's batches are all done (else the schedule ends mid-epoch).
        log: the run's log.
        out: the run directory.
        monitor: the run's collapse monitor, or None.
    """
    is_main = dist_env()[0] == 0
    spreads: dict[str, float] | None = {} if monitor is not None else None
    per = validate_datasets(run.model, val_sets, run.data, run.device, spreads) if is_main and val_sets else {}
    score = float(np.mean(list(per.values()))) if per else None  # each val set weighs the same
    if score is None and run.state["epoch_losses"]:
        score = float(np.mean(run.state["epoch_losses"]))
    spread = min(spreads.values()) if spreads else None
    if score is not None:
        log.write({"step": run.state["step"], "epoch": current_epoch(run.state), "val_loss": score,
                   **{f"val_loss/{k}": v for k, v in per.items()},
                   **({"val_disp_spread": spread} if spread is not None else {})})
    if monitor is not None:
        log.warn(monitor.validation(run.state["step"], spread), current_epoch(run.state))
    epoch = current_epoch(run.state)
    if epoch_done:
        run.state["epoch"] += 1
        run.state["batch_in_epoch"] = 0
        run.state["epoch_losses"] = []
    better = broadcast_object(is_main and score is not None and score < run.state["best"])
    if better:
        run.state["best"], run.state["best_step"] = score, run.state["step"]
    if score is not None:
        log.validation(run.state["step"], epoch, score, per, out / "best.pt" if better else None, run.state["best"],
                       run.state["best_step"])
    save_run(run, out / "last.pt")
    if better:
        save_weights(run, out / "best.pt", run.state["best"])


# ----------------------------------------------------------------------------------------------- fit
def fit(cfg: Config, data: Sequence[str | Path], out: str | Path, device: str = "auto", max_steps: int | None = None,
        resume: bool = True, progress: bool = True, on_step: Callable[[int, dict], None] | None = None,
        init: str | Path | None = None, model_cls: type[KBRModel] = KBRModel,
        init_nets: tuple[str, ...] = ("depth", "pose"), config_name: str | None = None) -> dict:
    """Train from a resolved config.

    Args:
        cfg: resolved config (see ``train/configs/kbr.yaml``).
        data: curated dataset folders ``DIR/<dataset>``.
        out: run directory.
        device: ``cpu``, ``cuda`` or ``auto``.
        max_steps: stop after this many optimizer steps, or at the schedule's end when sooner (overrides
            ``train.max_steps``); the schedule never depends on it.
        resume: continue from ``out/last.pt`` when present.
        progress: show progress on rank 0: a rich bar on a terminal, else a plain line every ``train.log_every``
            steps (step, loss, samples/s, time left); the schedule is printed at the start either way.
        on_step: ``on_step(step, record)`` after every step (tests use it to simulate a kill).
        init: start the nets from this checkpoint (ours or the KBR authors' Lightning ``.ckpt``): the depth net,
            and the pose net where it has one (``train.start``); the optimizer starts fresh. A run
            that resumes from ``out/last.pt`` ignores it.
        model_cls: the objective's module: ``KBRModel``, or a subclass that overrides ``KBRModel.nets``.
        init_nets: the nets ``init`` fills (``depth``, ``pose``); the others start from their configured weights.
        config_name: the config as the user named it (``--config``), recorded in ``config.yaml``
            (``resolved.sessions``).

    Returns:
        Summary: steps, epoch (1-based, of the last step) and epochs (of the schedule), skipped steps, last and
        best losses (``best`` is inf before the first validation), ``best_step`` (None before it),
        ``next_validation`` (the step of the next validation point, None at the schedule's end), seconds,
        ``already_finished`` (the resumed run had nothing left to do: no step was taken), ``total_steps`` (the
        schedule's) and ``interrupted`` (the signal that stopped the run after saving ``last.pt``, or None).

    Raises:
        ConfigError: an unknown timm encoder (checked before anything is built), an epoch without a batch, a
            resume on other data or one that would change the schedule, or an ``init`` checkpoint that is
            unreadable, unsafe or of another architecture.
        DataError: a dataset that cannot be trained on.
    """
    rank, world, _ = dist_env()
    out = Path(out)
    if max_steps is not None:
        cfg = cfg.replace("train", max_steps=int(max_steps))
    check_encoders(cfg.model)
    last = out / "last.pt"
    resumed = resume and last.is_file()
    # weights found (or a one-line error) before any data is read
    start = plan_start(cfg, out, resumed, init, tuple(init_nets))
    dev = init_distributed(device)
    tc, dc, oc, ac = cfg.train, cfg.data, cfg.optim, cfg.aug
    seed = cfg.seed
    seed_everything(seed)
    is_main = rank == 0

    # photometric augmentation per batch on the device: loader workers then only decode and crop
    defer = ac.photometric_on == "device" or (ac.photometric_on == "auto" and dev.type == "cuda")
    train_sets = build_datasets(cfg, data, "train", defer_photometric=defer)
    val_sets = build_datasets(cfg, data, "val") if is_main else []
    n_per = [s.spec.n_per_epoch for s in train_sets]
    loader = build_loader(train_sets, n_per, dc.batch_size, dc.workers, seed, rank, world,
                          pin_memory=dev.type == "cuda", **mixing(dc, train_sets))
    batches_per_epoch = len(loader.batch_sampler)
    if batches_per_epoch == 0:
        raise ConfigError(f"an epoch has no batch: n_per_epoch {n_per} with batch_size {dc.batch_size} x "
                          f"{world} processes")
    accumulate = oc.accumulate
    steps_per_epoch = math.ceil(batches_per_epoch / accumulate)  # optimizer steps (Lightning also steps on a rest)
    total, drop_at = oc.schedule(steps_per_epoch)
    stop = min(tc.max_steps or total, total)
    epochs = math.ceil(total / steps_per_epoch)

    run = build_run(start.cfg, dev, total, drop_at, model_cls)  # nets a checkpoint fills: pretrained=False
    run.cfg = cfg
    run.provenance = {"data": data_records(data), "sessions": []}  # a resume checks it and restores the sessions
    if is_main:  # the size of each net and its parts (train/models.py: param_counts)
        print(format_param_counts(param_counts(run.model.depth, run.model.pose)), flush=True)
    if resumed:
        resume_run(run, last)
    else:
        apply_start(start, run.model, init, verbose=is_main)
    def next_validation() -> int | None:  # validation points: each epoch's end and the schedule's end
        step = run.state["step"]
        return None if step >= total else min(total, (step // steps_per_epoch + 1) * steps_per_epoch)

    summary = {"steps": run.state["step"], "epoch": current_epoch(run.state), "epochs": epochs,
               "skipped": run.state["skipped"], "loss": float("nan"), "best": run.state["best"],
               "best_step": run.state["best_step"], "next_validation": next_validation(), "resumed": resumed,
               "seconds": 0.0, "samples_per_s": 0.0, "world_size": world, "total_steps": total,
               "already_finished": resumed and run.state["step"] >= stop, "interrupted": None}
    if summary["already_finished"]:  # nothing to do: leave config.yaml, log.jsonl and the checkpoints alone
        return summary
    run.provenance["sessions"].append(session_record(config_name, dev, world, run.state["step"], stop))
    run.ddp = wrap_ddp(run.model, dev)
    if is_main:
        if resumed:
            print(f"resumed from {last} at step {run.state['step']} (epoch {current_epoch(run.state)}/{epochs})",
                  flush=True)
        out.mkdir(parents=True, exist_ok=True)
        save_config({**cfg.to_dict(), "resolved": {
                                         "data": run.provenance["data"], "device": str(dev), "world_size": world,
                                         "total_steps": total, "drop_at": drop_at, "stop_at": stop,
                                         "steps_per_epoch": steps_per_epoch, "batches_per_epoch": batches_per_epoch,
                                         "accumulate": accumulate, "epochs": epochs, "weights": start.weights,
                                         "sessions": run.provenance["sessions"]}}, out / "config.yaml")
    log = RunLog(out / "log.jsonl" if is_main else None, stop, run.state["step"], progress and is_main, epochs,
                 tb=out / "tb" if is_main and tc.tensorboard else None)
    t0 = time.perf_counter()
    last_loss, rate = float("nan"), 0.0
    # a collapsed depth net still lowers the loss: say so in the log and summary
    monitor = CollapseMonitor(hint=collapse_hint(start.weights))
    if is_main:
        print("\n".join(describe_schedule(cfg, [s.spec for s in train_sets], batches_per_epoch, total, drop_at,
                                           run.state["step"], stop, world)), flush=True)
    run.model.train()
    with stop_on_signals(run), contextlib.closing(log):
        while run.state["step"] < stop and not run.stop:
            loader.batch_sampler.set_epoch(run.state["epoch"], run.state["batch_in_epoch"])
            loader.generator = torch.Generator().manual_seed(seed * 1000 + run.state["epoch"])
            tick = time.perf_counter()
            micro: list[dict] = []
            wait, since = 0.0, tick  # seconds of this step spent waiting for the loader; since the last batch
            left = batches_per_epoch - run.state["batch_in_epoch"]  # micro-batches this epoch still has
            for batch in loader:
                wait += time.perf_counter() - since
                micro.append(apply_batch(to_device(batch, dev)))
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
                    run.state["epoch_losses"].append(last_loss)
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
                if run.state["step"] >= stop or run.stop:
                    break
                since = time.perf_counter()  # logging and checkpoints are not loader waits
            if run.stop:  # SIGINT/SIGTERM somewhere: keep the step just taken, resume from it
                save_run(run, last)
                break
            epoch_done = run.state["batch_in_epoch"] >= batches_per_epoch
            if epoch_done or run.state["step"] >= total:  # a validation point of the schedule
                end_epoch(run, val_sets, epoch_done, log, out, monitor)
            elif run.state["step"] >= stop and run.state["step"] % tc.ckpt_every:  # --max-steps: last.pt only
                save_run(run, last)
    summary.update(steps=run.state["step"], epoch=current_epoch(run.state), skipped=run.state["skipped"],
                   loss=last_loss, best=run.state["best"], best_step=run.state["best_step"],
                   next_validation=next_validation(), seconds=time.perf_counter() - t0, samples_per_s=rate,
                   warnings=monitor.summary(), interrupted=(run.interrupted or "signal") if run.stop else None)
    barrier()
    return summary
