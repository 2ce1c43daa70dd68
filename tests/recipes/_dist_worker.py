"""Run by test_distributed.py under ``torchrun --nproc_per_node 2`` (gloo): the collectives.

Usage: ``torchrun --standalone --nproc_per_node 2 _dist_worker.py OUT.pt``; rank 0 saves what
it computed to ``OUT.pt``. A fresh interpreter per rank (not a fork of pytest, which can
deadlock on the threads a test session has started).
"""

import sys

import torch
import torch.distributed as dist

from torchrl_goalplan.distributed import (
    GradientAverager,
    average_buffers,
    broadcast_modules,
    clip_grad_norm_,
    current,
)
from torchrl_goalplan.modules.trajectory_vqvae import VectorQuantizerEMA


def main(out_path: str) -> None:
    dist.init_process_group("gloo")
    rank = current().rank
    torch.manual_seed(0)
    x = torch.randn(16, 4)
    shard = x[rank * 8 : (rank + 1) * 8]

    # the EMA codebook update sees the global batch
    quantizer = VectorQuantizerEMA(num_codes=6, code_dim=4, dead_code_patience=None)
    quantizer.train()
    quantizer(shard)

    # gradients averaged before the step; clipping sees the averaged gradient
    lin = torch.nn.Linear(4, 1)
    torch.manual_seed(rank)  # different initial weights on each rank ...
    lin.reset_parameters()
    bn = torch.nn.BatchNorm1d(4)
    bn(shard)
    broadcast_modules({"lin": lin})  # ... until rank 0's win
    opt = torch.optim.SGD(lin.parameters(), lr=0.1)
    averager = GradientAverager({"lin": opt})
    lin(shard).pow(2).mean().backward()
    norm = clip_grad_norm_(lin.parameters(), 0.5)
    opt.step()
    averager.remove()
    average_buffers({"bn": bn})
    if rank == 0:
        out = {
            "codebook": quantizer.codebook,
            "weight": lin.weight.detach(),
            "norm": norm,
            "bn_mean": bn.running_mean,
            "world_size": current().world_size,
        }
        torch.save(out, out_path)
    dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
