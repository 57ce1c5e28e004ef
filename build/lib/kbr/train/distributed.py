"""Distributed helpers: torchrun's environment, process-group set-up and the collectives the loop uses.

Outside ``torchrun`` (or with one process) every collective is a no-op that returns its input, so the loop
is written once for both cases.
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.distributed as dist
import torch.nn as nn


def dist_env() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from torchrun's environment; ``(0, 1, 0)`` outside it."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def is_main_process() -> bool:
    """True on rank 0 (and outside torchrun)."""
    return dist_env()[0] == 0


def world_size() -> int:
    """Processes in the initialised process group (1 when there is none)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def init_distributed(device: str = "auto") -> torch.device:
    """Join torchrun's process group (when there are several processes) and pick this process's device.

    Args:
        device: ``cpu``, ``cuda`` (this process's ``LOCAL_RANK`` GPU) or ``auto`` (``cuda`` when available).

    Returns:
        The device this process trains on (made the current CUDA device when it is one).
    """
    _, world, local_rank = dist_env()
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    dev = torch.device(f"cuda:{local_rank}" if device == "cuda" else device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return dev


def wrap_ddp(model: nn.Module, device: torch.device) -> nn.Module:
    """``model`` under ``DistributedDataParallel`` with several processes; ``model`` itself otherwise."""
    if world_size() == 1:
        return model
    local_rank = dist_env()[2]
    return nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None)


def all_reduce_min(x: torch.Tensor) -> torch.Tensor:
    """Element-wise minimum over processes, in place; returns ``x``."""
    if world_size() > 1:
        dist.all_reduce(x, op=dist.ReduceOp.MIN)
    return x


def all_reduce_mean(x: torch.Tensor) -> torch.Tensor:
    """Element-wise mean over processes, in place; returns ``x``."""
    world = world_size()
    if world > 1:
        dist.all_reduce(x)
        x /= world
    return x


def all_gather_object(obj: Any) -> list:
    """Every process's ``obj``, in rank order (``[obj]`` with one process)."""
    world = world_size()
    if world == 1:
        return [obj]
    gathered = [None] * world
    dist.all_gather_object(gathered, obj)
    return gathered


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every process."""
    if world_size() == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src)
    return box[0]


def barrier() -> None:
    """Wait for every process (a no-op with one)."""
    if world_size() > 1:
        dist.barrier()


def cleanup() -> None:
    """Leave the process group, when one is initialised."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
