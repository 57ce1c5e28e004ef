"""The training loop: plain PyTorch, DDP under ``torchrun``, exact resumption, JSONL log, rich progress.

``fit(cfg, data, out)`` trains from a resolved config. The run directory ``out`` holds ``config.yaml``,
``log.jsonl``, ``last.pt`` (every ``train.ckpt_every`` steps, at each epoch end and at the end) and ``best.pt``
(lowest validation loss, or lowest epoch train loss when no dataset has val frames). Calling ``fit`` again
on the same ``out`` resumes from ``last.pt``: model, optimizer, scheduler, scaler, RNG states, epoch, step and
the position inside the epoch.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from train.augment import AugConfig
from train.config import save_config
from train.data import N_PER_EPOCH, DatasetSpec, SupportDataset, _lookup, build_loader
from train.objective import KBRModel

CKPT_FORMAT = 1


# ----------------------------------------------------------------------------------------------- setup
def dist_env() -> tuple[int, int, int]:
    """(rank, world_size, local_rank) from torchrun's environment (0, 1, 0 outside it)."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def aug_config(cfg: dict) -> AugConfig:
    a = cfg.get("aug", {})
    known = AugConfig.__dataclass_fields__
    return AugConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in a.items() if k in known})


def dataset_specs(cfg: dict, data: Sequence[str | Path]) -> list[DatasetSpec]:
    d = cfg["data"]
    specs = []
    for path in data:
        path = Path(path)
        size = tuple(d.get("sizes", {}).get(path.name, d["size"]))
        n = int(_lookup({**N_PER_EPOCH, **d.get("n_per_epoch", {})}, path.name))
        specs.append(DatasetSpec(path, size=size, n_per_epoch=n, k_max={**{"default": 5}, **d.get("k_max", {})}))
    return specs


def build_datasets(cfg: dict, data: Sequence[str | Path], split: str = "train") -> list[SupportDataset]:
    """One :class:`SupportDataset` per ``--data`` path (val: k = 1, no augmentation; absent splits dropped)."""
    from train.data import DataError

    d = cfg["data"]
    learn_K = cfg["model"]["pose"].get("learn_K", True)
    out = []
    for spec in dataset_specs(cfg, data):
        if split == "train":
            out.append(SupportDataset(spec, "train", aug_config(cfg), fixed_supp=d.get("fixed_supp", False),
                                      require_K=not learn_K, max_retries=d.get("max_retries", 10)))
        else:
            try:
                out.append(SupportDataset(spec, split, AugConfig.off(), fixed_supp=True, require_K=not learn_K))
            except DataError:
                continue
    return out


def lr_lambda(warmup: int, total: int, drop_at: int, gamma: float) -> Callable[[int], float]:
    """Linear warm-up over ``warmup`` steps, then x``gamma`` from step ``drop_at`` on."""
    def f(step: int) -> float:
        w = min(1.0, (step + 1) / max(1, warmup))
        return w * (gamma if step >= drop_at else 1.0)
    return f


def param_groups(model: KBRModel, cfg: dict) -> list[dict]:
    o = cfg["optim"]
    enc = list(model.depth.encoder.parameters())
    ids = {id(p) for p in enc}
    rest = [p for p in model.parameters() if id(p) not in ids]
    return [{"params": enc, "lr": o["lr"] * o.get("encoder_lr_mult", 1.0), "name": "depth_encoder"},
            {"params": rest, "lr": o["lr"], "name": "rest"}]


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` by temporary name and rename: a kill never leaves a half-written checkpoint."""
    tmp = path.with_name(f".tmp-{path.name}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def rng_state() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(s: dict) -> None:
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


@torch.no_grad()
def validate(model: KBRModel, datasets: list[SupportDataset], cfg: dict, device: torch.device) -> float | None:
    """Mean loss over up to ``data.val_batches`` fixed batches of each val set (k = 1, no augmentation)."""
    if not datasets:
        return None
    was = model.training
    model.eval()
    losses = []
    bs, nb = cfg["data"]["batch_size"], cfg["data"].get("val_batches", 50)
    g = torch.get_rng_state()
    torch.manual_seed(0)  # the automask's tie-breaking noise: same for every validation
    for ds in datasets:
        n = min(len(ds), bs * nb)
        for start in range(0, n - bs + 1, bs) if n >= bs else [0]:
            items = [ds[(i, i)] for i in range(start, min(n, start + bs))]
            batch = _to({k: torch.stack([it[k] for it in items]) for k in ("imgs", "aug", "K")}, device)
            loss, _ = model(batch)
            losses.append(float(loss))
    torch.set_rng_state(g)
    model.train(was)
    return float(np.mean(losses)) if losses else None


# ----------------------------------------------------------------------------------------------- fit
def fit(cfg: dict, data: Sequence[str | Path], out: str | Path, device: str = "auto", max_steps: int | None = None,
        resume: bool = True, progress: bool = True, on_step: Callable[[int, dict], None] | None = None) -> dict:
    """Train from a resolved config.

    Args:
        cfg: resolved config (see ``train/configs/kbr.yaml``).
        data: curated dataset folders ``DIR/<dataset>``.
        out: run directory.
        device: ``cpu``, ``cuda`` or ``auto``.
        max_steps: stop after this many optimizer steps (overrides ``train.max_steps``; the schedule is laid
            over this many steps).
        resume: continue from ``out/last.pt`` when present.
        progress: show a rich progress bar (rank 0).
        on_step: ``on_step(step, record)`` after every step (tests use it to simulate a kill).

    Returns:
        Summary: steps, epochs, skipped steps, last and best losses, seconds.
    """
    import torch.distributed as dist

    rank, world, local_rank = dist_env()
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    dev = torch.device(f"cuda:{local_rank}" if device == "cuda" else device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    out = Path(out)
    if max_steps is not None:
        cfg = {**cfg, "train": {**cfg.get("train", {}), "max_steps": int(max_steps)}}
    tc, oc, dc = cfg.get("train", {}), cfg["optim"], cfg["data"]
    seed = int(cfg.get("seed", 0))
    seed_everything(seed)
    is_main = rank == 0

    train_sets = build_datasets(cfg, data, "train")
    val_sets = build_datasets(cfg, data, "val") if is_main else []
    n_per = [s.spec.n_per_epoch for s in train_sets]
    loader = build_loader(train_sets, n_per, dc["batch_size"], dc.get("workers", 4), aug_config(cfg), seed, rank,
                          world, pin_memory=dev.type == "cuda")
    sampler = loader.batch_sampler
    steps_per_epoch = len(sampler)
    if steps_per_epoch == 0:
        raise ValueError(f"an epoch has no batch: n_per_epoch {n_per} with batch_size {dc['batch_size']} x "
                         f"{world} processes")
    total = int(tc.get("max_steps") or oc["epochs"] * steps_per_epoch)
    drop_at = int(round(total * oc.get("drop_epoch", oc["epochs"]) / oc["epochs"]))

    model = KBRModel(cfg).to(dev)
    amp = tc.get("amp", "bf16") if dev.type == "cuda" else "none"
    if amp in ("bf16", "fp16"):
        dtype = torch.bfloat16 if amp == "bf16" else torch.float16
        model.autocast = lambda: torch.autocast("cuda", dtype=dtype)
    scaler = torch.amp.GradScaler("cuda", enabled=amp == "fp16")
    optimizer = torch.optim.AdamW(param_groups(model, cfg), lr=oc["lr"], weight_decay=oc["weight_decay"])
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(oc.get("warmup_steps", 0), total, drop_at,
                                                                       oc.get("drop_gamma", 0.1)))
    state = {"step": 0, "epoch": 0, "batch_in_epoch": 0, "best": math.inf, "skipped": 0}
    last, best_path = out / "last.pt", out / "best.pt"
    resumed = False
    if resume and last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model.depth.load_state_dict(ck["model"]["depth"])
        model.pose.load_state_dict(ck["model"]["pose"])
        optimizer.load_state_dict(ck["optimizer"])
        scheduler.load_state_dict(ck["scheduler"])
        scaler.load_state_dict(ck["scaler"])
        state = {k: ck[k] for k in state}
        set_rng_state(ck["rng"][rank] if rank < len(ck["rng"]) else ck["rng"][0])
        resumed = True
    ddp = model
    if world > 1:
        ddp = nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if dev.type == "cuda" else None)
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_config({**cfg, "resolved": {"data": [str(p) for p in data], "device": str(dev), "world_size": world,
                                         "total_steps": total, "drop_at": drop_at,
                                         "steps_per_epoch": steps_per_epoch}}, out / "config.yaml")

    def checkpoint(path: Path, extra: dict | None = None) -> None:
        rngs = [rng_state()]
        if world > 1:
            gathered = [None] * world
            dist.all_gather_object(gathered, rngs[0])
            rngs = gathered
        if is_main:
            save_checkpoint(path, {"kbr_format": CKPT_FORMAT, "config": cfg,
                                   "model": {"depth": model.depth.state_dict(), "pose": model.pose.state_dict()},
                                   "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                                   "scaler": scaler.state_dict(), "rng": rngs, **state, **(extra or {})})

    log = open(out / "log.jsonl", "a") if is_main else None  # noqa: SIM115
    bar = None
    if is_main and progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
        bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                       TimeRemainingColumn(), transient=False)
        task = bar.add_task("train", total=total, completed=state["step"], info="")
        bar.start()
    t0 = time.perf_counter()
    epoch_losses, last_loss, rate = [], float("nan"), 0.0
    model.train()
    try:
        while state["step"] < total:
            sampler.set_epoch(state["epoch"], state["batch_in_epoch"])
            loader.generator = torch.Generator().manual_seed(seed * 1000 + state["epoch"])
            tick = time.perf_counter()
            for batch in loader:
                batch = _to(batch, dev)
                loss, stats = ddp(batch)
                finite = torch.isfinite(loss.detach()).float()
                if world > 1:
                    dist.all_reduce(finite, op=dist.ReduceOp.MIN)
                optimizer.zero_grad(set_to_none=True)
                if finite.item() < 1:  # never train on a non-finite loss: skip and count
                    state["skipped"] += 1
                else:
                    scaler.scale(loss).backward()
                    if oc.get("grad_clip"):
                        scaler.unscale_(optimizer)
                        torch.nn.utils.clip_grad_norm_(model.parameters(), oc["grad_clip"])
                    scaler.step(optimizer)
                    scaler.update()
                scheduler.step()
                state["step"] += 1
                state["batch_in_epoch"] += 1
                lv = loss.detach().float().clone()
                if world > 1:
                    dist.all_reduce(lv)
                    lv /= world
                last_loss = float(lv)
                if math.isfinite(last_loss):
                    epoch_losses.append(last_loss)
                now = time.perf_counter()
                rate = batch["imgs"].shape[0] * world / max(now - tick, 1e-9)
                tick = now
                rec = {"step": state["step"], "epoch": state["epoch"], "loss": last_loss, **stats,
                       "lr": scheduler.get_last_lr()[-1], "samples_per_s": rate, "skipped": state["skipped"],
                       "hw": list(batch["imgs"].shape[-2:]), "time_s": now - t0}
                if is_main:
                    if state["step"] % tc.get("log_every", 20) == 0 or state["step"] == 1:
                        log.write(json.dumps(rec) + "\n")
                        log.flush()
                    if bar is not None:
                        bar.update(task, completed=state["step"],
                                   info=f"ep {state['epoch']} loss {last_loss:.4f} {rate:.1f} img/s")
                if state["step"] % tc.get("ckpt_every", 1000) == 0:
                    checkpoint(last)
                if on_step is not None:
                    on_step(state["step"], rec)
                if state["step"] >= total:
                    break
            epoch_done = state["batch_in_epoch"] >= steps_per_epoch
            if epoch_done or state["step"] >= total:
                score = validate(model, val_sets, cfg, dev) if is_main else None
                if score is None and epoch_losses:
                    score = float(np.mean(epoch_losses))
                if is_main and score is not None:
                    log.write(json.dumps({"step": state["step"], "epoch": state["epoch"], "val_loss": score}) + "\n")
                    log.flush()
                if epoch_done:
                    state["epoch"] += 1
                    state["batch_in_epoch"] = 0
                    epoch_losses = []
                better = is_main and score is not None and score < state["best"]
                if world > 1:
                    flag = [better]
                    dist.broadcast_object_list(flag, 0)
                    better = flag[0]
                if better:
                    state["best"] = score
                checkpoint(last)
                if better:
                    checkpoint(best_path)
    finally:
        if bar is not None:
            bar.stop()
        if log is not None:
            log.close()
    summary = {"steps": state["step"], "epochs": state["epoch"], "skipped": state["skipped"], "loss": last_loss,
               "best": state["best"], "resumed": resumed, "seconds": time.perf_counter() - t0,
               "samples_per_s": rate, "world_size": world}
    if world > 1:
        dist.barrier()
    return summary
