"""The optimiser and the learning-rate schedule: AdamW parameter groups, warm-up and drop.

The schedule's length comes from the config alone (``optim.epochs`` or ``optim.total_steps``, see
``OptimConfig.schedule``); ``train.max_steps`` only stops a run early.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch.nn as nn

from kbr.train.config import Config, OptimConfig
from kbr.train.data import DatasetSpec, lookup, lookup_key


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


def param_groups(model: nn.Module, optim: OptimConfig) -> list[dict]:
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


def describe_schedule(cfg: Config, specs: Sequence[DatasetSpec], batches_per_epoch: int, total: int, drop_at: int,
                      start: int, stop: int, world: int = 1) -> list[str]:
    """What a run will do, printed at its start.

    Each dataset's per-dataset values with the table key that gave them, then the schedule (steps an epoch, in
    all, the drop), this run's steps and its first validation point (each epoch's end and the schedule's end; a
    ``--max-steps`` stop before it writes ``last.pt`` only).

    Args:
        cfg: the run's config.
        specs: the training datasets' specs, in ``--data`` order.
        batches_per_epoch: loader batches in an epoch (per process).
        total: optimizer steps of the schedule.
        drop_at: the step of the learning-rate drop.
        start: steps already done (a resumed run).
        stop: the step this run stops at.
        world: processes.

    Returns:
        The lines, without newlines.
    """
    d, o, t = cfg.data, cfg.optim, cfg.train
    out = []
    for s in specs:
        size_key = f"data.sizes.{lookup_key(d.sizes, s.name)}" if lookup_key(d.sizes, s.name) != "default" else \
            "data.size"
        out.append(f"data {s.name}: {s.size[0]}x{s.size[1]} ({size_key}), {s.n_per_epoch} samples an epoch "
                   f"(data.n_per_epoch.{lookup_key(d.n_per_epoch, s.name)}), support gap up to "
                   f"{lookup(s.k_max, s.name)} (data.k_max.{lookup_key(s.k_max, s.name)}; a category's entry first)")
    per_epoch = math.ceil(batches_per_epoch / o.accumulate)
    first_val = min(total, (start // per_epoch + 1) * per_epoch)  # validation points are the schedule's alone
    epochs = math.ceil(total / per_epoch)
    out.append(f"schedule: {batches_per_epoch} batches of {d.batch_size} x {world} process(es) an epoch = "
               f"{per_epoch} optimizer steps (optim.accumulate {o.accumulate}); {epochs} epochs = {total} steps, "
               f"lr x{o.drop_gamma} from step {drop_at}")
    points = "each epoch's end" + (f" and the schedule's (step {total})" if total % per_epoch else "")
    first = f"the first at step {first_val}" + (f", after this run stops at step {stop}: it writes last.pt only"
                                                if first_val > stop else "")
    out.append(f"this run: steps {start + 1}..{stop}; validation and best.pt at {points} ({first}); last.pt every "
               f"{t.ckpt_every} steps and at the end; Ctrl-C or SIGTERM saves last.pt")
    return out
