"""Two gloo processes train the real nets under DDP (no ``find_unused_parameters``): every parameter gets a
gradient at every step, the gradients are the same on both ranks and so are the weights after the step, also
when a step accumulates two micro-batches."""

from __future__ import annotations

import json
import os
import socket
from datetime import timedelta
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

CONFIGS = {
    "dispnet": ("tiny", []),
    # the KBR++ nets of the torchrun check in issue 13: DPT on BEiT-B (the same code as BEiT-L)
    "dpt": ("kbr_pp", ["model.depth.encoder=beit_base_patch16_224", "model.depth.pretrained=false",
                       "model.pose.encoder=resnet10t", "model.pose.pretrained=false"]),
}
SIZES = {"dispnet": (64, 96), "dpt": (80, 112)}  # 80x112: a 5x7 token grid (odd sides)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, decoder: str, out: str) -> None:
    import torch.distributed as dist

    from kbr.train.config import load_config
    from kbr.train.distributed import wrap_ddp
    from kbr.train.trainer import build_run, train_step

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port), HF_HUB_OFFLINE="1")
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=timedelta(seconds=300))
    try:
        name, sets = CONFIGS[decoder]
        cfg = load_config(name, [*sets, "optim.accumulate=2"])
        torch.manual_seed(rank)  # different initial weights: DDP must broadcast rank 0's
        dev = torch.device("cpu")
        run = build_run(cfg, dev, 2, 1)
        run.ddp = wrap_ddp(run.model, dev)
        assert isinstance(run.ddp, torch.nn.parallel.DistributedDataParallel)
        assert not run.ddp.find_unused_parameters
        g = torch.Generator().manual_seed(100 + rank)  # each rank its own batch
        h, w = SIZES[decoder]
        steps = []
        for n_micro in (1, 2):  # the reported crash came at the second forward pass; the second step
            # accumulates two micro-batches (no all-reduce on the first: DDP's no_sync)
            micro = [torch.rand(1, 3, 3, h, w, generator=g) for _ in range(n_micro)]
            loss, _ = train_step(run, [{"imgs": x, "aug": x, "K": None} for x in micro])
            params = dict(run.model.named_parameters())
            missing = [n for n, p in params.items() if p.requires_grad and p.grad is None]
            grads = torch.stack([p.grad.double().sum() for p in params.values() if p.grad is not None])
            weights = torch.stack([p.detach().double().sum() for p in params.values()])
            both = [torch.zeros_like(grads) for _ in range(world)]
            dist.all_gather(both, grads)
            w_both = [torch.zeros_like(weights) for _ in range(world)]
            dist.all_gather(w_both, weights)
            steps.append({"loss": loss, "missing": missing, "n_params": len(params),
                          "grads_equal": bool(torch.allclose(both[0], both[1], rtol=1e-6, atol=1e-9)),
                          "weights_equal": bool(torch.equal(w_both[0], w_both[1]))})
        Path(out, f"rank{rank}.json").write_text(json.dumps(steps))
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("decoder", ["dispnet", "dpt"])
def test_ddp_two_processes_every_parameter_trained(decoder, tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), decoder, str(tmp_path)), nprocs=2, join=True)
    for rank in (0, 1):
        steps = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert len(steps) == 2
        for s in steps:
            assert s["missing"] == [], f"rank {rank}: parameters without a gradient: {s['missing'][:5]}"
            assert s["grads_equal"] and s["weights_equal"]
            assert s["loss"] == s["loss"] and s["n_params"] > 50  # finite loss, the real nets
