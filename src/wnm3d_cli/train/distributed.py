"""Process-group plumbing for torchrun: which rank this is, and gradient / metric averaging.

Gradients are averaged with one flattened all-reduce after backward rather than through the DDP
wrapper, because the training objective calls several model methods (encoders, context, DiT) and
not one ``forward``; the arithmetic is DDP's (mean over ranks of equal local batches).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Distributed:
    rank: int
    world_size: int
    local_rank: int = 0  # this process's GPU on its node

    @classmethod
    def single(cls) -> "Distributed":
        return cls(0, 1)

    @classmethod
    def from_torchrun(cls) -> "Distributed":
        """Join the process group torchrun describes (gloo on CPU, nccl on CUDA, one GPU per rank)."""
        if not dist.is_initialized():
            if torch.cuda.is_available():
                torch.cuda.set_device(dist.get_node_local_rank(fallback_rank=0))
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        return cls(dist.get_rank(), dist.get_world_size(), dist.get_node_local_rank(fallback_rank=0))

    @property
    def device(self) -> torch.device:
        """The device this rank trains on: its own GPU when there are GPUs, else the CPU."""
        if torch.cuda.is_available():
            return torch.device("cuda", self.local_rank % torch.cuda.device_count())
        return torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    def sync_gradients(self, params) -> None:
        if not self.active:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world_size
        offset = 0
        for g in grads:
            n = g.numel()
            g.copy_(flat[offset : offset + n].view_as(g))
            offset += n

    def mean(self, value: float) -> float:
        if not self.active:
            return float(value)
        t = torch.tensor([float(value)], dtype=torch.float64)
        dist.all_reduce(t)
        return float(t.item() / self.world_size)

    def barrier(self) -> None:
        if self.active:
            dist.barrier()
