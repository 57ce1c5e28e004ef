"""The optimiser and the learning-rate schedule: AdamW parameter groups, warm-up and drop.

The schedule's length comes from the config alone (``optim.epochs`` or ``optim.total_steps``, see
``OptimConfig.schedule``); ``train.max_steps`` only stops a run early.
"""

from __future__ import annotations

from collections.abc import Callable

import torch.nn as nn

from train.config import OptimConfig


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
