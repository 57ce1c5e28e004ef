"""Validation: the mean loss of each val set over a fixed sample spread over all its videos."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from kbr.train.config import DataConfig
from kbr.train.data import SupportDataset
from kbr.train.monitor import validation_spread
from kbr.train.objective import KBRModel


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch's tensors on ``device`` (non-blocking); other values as they are."""
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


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
            batch = to_device({k: torch.stack([it[k] for it in items]) for k in ("imgs", "aug", "K")}, device)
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
