"""The datasets of a config and their batches: building, mixing, sampling, collation, the DataLoader.

:class:`MixedBatchSampler` draws every epoch's keys ``(dataset, target, seed, batch_seed)`` from ``(seed, epoch)``,
so a run resumed mid-epoch sees exactly the batches it would have seen; each batch comes from one dataset and
shares one batch seed (one AR-Aug plan, so one image size). The batches of the datasets follow each other
round-robin (the authors' ``ConcatDataLoader``, items drawn with replacement) or in one shuffled order
(``data.mix``). The samples themselves are ``train.data``'s.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from itertools import zip_longest
from pathlib import Path

import numpy as np
import torch

from kbr.train.config import AugConfig, Config
from kbr.train.data import DataError, DatasetSpec, SupportDataset, lookup, lookup_key
from kbr.train.interrupt import ignore_signals
from kbr.train.sections import DataConfig, default_of


class MixedDataset(torch.utils.data.Dataset):
    """Several :class:`SupportDataset`; keys are ``(dataset, index, seed[, batch_seed])``."""

    def __init__(self, datasets: Sequence[SupportDataset]):
        self.datasets = list(datasets)

    def __len__(self) -> int:
        return sum(len(d) for d in self.datasets)

    def __getitem__(self, key) -> dict:
        ds, *rest = key
        item = self.datasets[ds][tuple(rest)]
        item["dataset"] = ds
        return item


class MixedBatchSampler(torch.utils.data.Sampler):
    """Per epoch, ``n_per_epoch[d]`` targets of each dataset (redrawn every epoch), batched per dataset.

    ``mix="round_robin"`` (the authors' ``ConcatDataLoader``, src/utils/loader.py, over datasets whose items are
    drawn with replacement, src/datasets/base.py ``randomize``): one batch of each dataset in turn, in ``order``,
    until the shorter ones run out. ``mix="shuffle"``: the items drawn without replacement (with it only when a
    dataset has fewer targets than it draws), and the batches of all datasets in one shuffled order. Either way the
    batches are dealt to ranks round-robin (equal counts per rank).

    Args:
        sizes: targets per dataset.
        n_per_epoch: images per dataset per epoch.
        batch_size: per rank.
        seed: run seed.
        rank: this process's rank.
        world_size: number of processes.
        mix: ``round_robin`` or ``shuffle``.
        order: the dataset indices in round-robin order (None: as given).
    """

    def __init__(self, sizes: Sequence[int], n_per_epoch: Sequence[int], batch_size: int, seed: int = 0,
                 rank: int = 0, world_size: int = 1, mix: str = default_of(DataConfig, "mix"),
                 order: Sequence[int] | None = None):
        if len(sizes) != len(n_per_epoch) or not sizes:
            raise ValueError("need one n_per_epoch per dataset")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if mix not in ("round_robin", "shuffle"):
            raise ValueError(f"mix must be round_robin or shuffle, got {mix!r}")
        self.order = list(range(len(sizes))) if order is None else [int(d) for d in order]
        if sorted(self.order) != list(range(len(sizes))):
            raise ValueError(f"order must be a permutation of the {len(sizes)} datasets, got {self.order}")
        self.sizes, self.n, self.mix = list(sizes), list(n_per_epoch), mix
        self.batch_size, self.seed, self.rank, self.world_size = batch_size, seed, rank, world_size
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Select the epoch's draw; ``start`` skips that many of this rank's batches (mid-epoch resumption)."""
        self.epoch, self.start = epoch, start

    def batches(self) -> list[list[tuple[int, int, int, int]]]:
        """This rank's batches of the epoch, each a list of (dataset, target index, sample seed, batch seed)."""
        rng = np.random.default_rng([self.seed, self.epoch])
        per_set: list[list] = []
        for d, (size, n) in enumerate(zip(self.sizes, self.n)):
            if self.mix == "round_robin":
                idx = rng.integers(size, size=n)  # each item uniformly at random, as the authors' randomize
            else:
                idx = rng.choice(size, size=n, replace=n > size)
            seeds = rng.integers(1 << 62, size=n)
            bseeds = np.random.default_rng([self.seed, self.epoch, 1 + d]).integers(1 << 62, size=n // self.batch_size)
            per_set.append([])
            for b in range(n // self.batch_size):
                sl = slice(b * self.batch_size, (b + 1) * self.batch_size)
                per_set[d].append([(d, int(i), int(s), int(bseeds[b])) for i, s in zip(idx[sl], seeds[sl])])
        if self.mix == "round_robin":
            turns = zip_longest(*(per_set[d] for d in self.order))
            out = [b for turn in turns for b in turn if b is not None]
        else:
            out = [b for batches in per_set for b in batches]
            out = [out[i] for i in rng.permutation(len(out))]
        per_rank = len(out) // self.world_size
        return out[self.rank::self.world_size][:per_rank]

    def __len__(self) -> int:
        return sum(n // self.batch_size for n in self.n) // self.world_size

    def __iter__(self) -> Iterator[list]:
        yield from self.batches()[self.start:]


def collate(items: list[dict]) -> dict:
    """Stack samples of one batch (one dataset, one AR-Aug plan, so one size) into a batch.

    Returns:
        ``imgs``, ``aug`` (B, 3, 3, h, w), ``K`` (B, 3, 3), ``has_K``, ``k``, ``retries``, ``dataset`` (B,) and
        ``meta`` (the samples' ``meta`` dicts); for deferred samples ``aug_plan`` (a list) instead of ``aug``.

    Raises:
        DataError: samples of different sizes (samples of one batch must share its batch seed).
    """
    sizes = {tuple(it["imgs"].shape[-2:]) for it in items}
    if len(sizes) > 1:
        raise DataError(f"a batch mixes image sizes {sorted(sizes)}: its samples need one batch seed")
    deferred = all("aug_plan" in it for it in items)
    batch = {k: torch.stack([it[k] for it in items]) for k in (("imgs", "K") if deferred else ("imgs", "aug", "K"))}
    if deferred:  # photometric augmentation happens on the training device (train.augment.apply_batch)
        batch["aug_plan"] = [it["aug_plan"] for it in items]
    for k in ("has_K", "k", "retries", "dataset"):
        batch[k] = torch.tensor([it.get(k, 0) for it in items])
    batch["meta"] = [it.get("meta", {}) for it in items]
    return batch


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # small per-sample ops: threads in every worker only oversubscribe the cores
    ignore_signals()  # Ctrl-C / SIGTERM reach the whole process group: the main process saves and stops


def build_loader(datasets: Sequence[SupportDataset], n_per_epoch: Sequence[int], batch_size: int, workers: int,
                 seed: int = 0, rank: int = 0, world_size: int = 1, pin_memory: bool = False,
                 mix: str = default_of(DataConfig, "mix"),
                 order: Sequence[int] | None = None) -> torch.utils.data.DataLoader:
    """A DataLoader over :class:`MixedDataset` with :class:`MixedBatchSampler` and :func:`collate`.

    Each dataset applies its own augmentations (``SupportDataset``'s ``AugConfig``); ``mix`` and ``order`` are the
    sampler's (:func:`mixing` gives a config's).
    """
    sampler = MixedBatchSampler([len(d) for d in datasets], n_per_epoch, batch_size, seed, rank, world_size, mix,
                                order)
    return torch.utils.data.DataLoader(
        MixedDataset(datasets), batch_sampler=sampler, num_workers=workers,
        collate_fn=collate, pin_memory=pin_memory, worker_init_fn=_worker_init,
        persistent_workers=False, prefetch_factor=4 if workers > 0 else None)


def mix_order(names: Sequence[str], order: Sequence[str]) -> list[int]:
    """Dataset indices in round-robin order.

    By the entry of ``order`` each name matches (the name, or a prefix of it, as ``train.data.lookup_key``), then
    the datasets it does not name, in the given order.
    """
    table = {key: i for i, key in enumerate(order)}
    rank = [table.get(lookup_key({**table, "default": None}, name), len(table)) for name in names]
    return sorted(range(len(names)), key=lambda i: rank[i])


def mixing(data: DataConfig, datasets: Sequence[SupportDataset]) -> dict:
    """``mix`` and ``order`` of :func:`build_loader` for a config's ``data`` section and its training datasets."""
    return {"mix": data.mix, "order": mix_order([d.spec.name for d in datasets], data.order)}


def dataset_specs(cfg: Config, data: Sequence[str | Path]) -> list[DatasetSpec]:
    """One :class:`DatasetSpec` per ``--data`` path: its size, images per epoch and support gaps (``data``)."""
    d = cfg.data
    specs = []
    for path in data:
        path = Path(path)
        size = tuple(lookup({**d.sizes, "default": d.size}, path.name))  # by name, then prefix (kitti_raw: kitti)
        n = int(lookup(d.n_per_epoch, path.name))
        specs.append(DatasetSpec(path, size=size, n_per_epoch=n, k_max=dict(d.k_max), draft=d.jpeg_draft))
    return specs


def build_datasets(cfg: Config, data: Sequence[str | Path], split: str = "train",
                   defer_photometric: bool = False) -> list[SupportDataset]:
    """One :class:`SupportDataset` per ``--data`` path (val: k = 1, no augmentation; absent splits dropped).

    ``defer_photometric`` (train only): the samples carry their photometric draws for the training device.
    """
    d = cfg.data
    learn_K = cfg.model.pose.learn_K
    out = []
    for spec in dataset_specs(cfg, data):
        rules = {"require_K": not learn_K, "test_supports": d.test_supports, "video_K": d.video_K}
        if split == "train":
            out.append(SupportDataset(spec, "train", cfg.aug, fixed_supp=d.fixed_supp, max_retries=d.max_retries,
                                      defer_photometric=defer_photometric, **rules))
        else:
            try:
                out.append(SupportDataset(spec, split, AugConfig.off(), fixed_supp=True, **rules))
            except DataError:
                continue
    return out
