"""Data-parallel training with PyTorch's own ``torch.distributed`` (launched by ``torchrun``).

``torchrun --nproc_per_node N -m nuplan_te_planner.cli train ...`` starts N processes with ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT`` in their environment (multi-node: torchrun's ``--nnodes``,
``--node_rank`` / ``--rdzv_endpoint`` flags). :meth:`Processes.from_environment` joins that process group (NCCL on
GPUs, gloo on CPUs); a plain ``te-planner train`` is one process and needs no process group.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, List

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Processes:
    """This process's place among the training processes (one process: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0 logs, validates and writes the checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_environment(cls, device: str) -> Processes:
        """Join torchrun's process group when ``WORLD_SIZE`` > 1 (``device`` "cuda" uses NCCL and this process's
        ``LOCAL_RANK`` GPU; otherwise gloo); else one process."""
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size <= 1:
            return cls()
        rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
        cuda = torch.device(device).type == "cuda"
        if not dist.is_initialized():
            if cuda:
                torch.cuda.set_device(local_rank)
            dist.init_process_group(backend="nccl" if cuda else "gloo")
        return cls(rank, world_size, local_rank)

    def device(self, device: str) -> torch.device:
        """The device of this process: with several processes on GPUs, GPU ``LOCAL_RANK``."""
        chosen = torch.device(device)
        if chosen.type == "cuda" and self.distributed:
            return torch.device("cuda", self.local_rank)
        return chosen

    def sum(self, tensor: torch.Tensor) -> torch.Tensor:
        """The element-wise sum of ``tensor`` over the processes (a copy; the tensor itself one process)."""
        if not self.distributed:
            return tensor
        total = tensor.detach().clone()
        dist.all_reduce(total, op=dist.ReduceOp.SUM)
        return total

    def any(self, flag: bool, device: torch.device) -> bool:
        """True on every process when ``flag`` is True on one of them (a stop decision all must take together)."""
        if not self.distributed:
            return flag
        return bool(self.sum(torch.tensor([float(flag)], device=device)).item() > 0)

    def gather(self, value: Any) -> List[Any]:
        """``value`` of every process, by rank (picklable objects)."""
        if not self.distributed:
            return [value]
        out: List[Any] = [None] * self.world_size
        dist.all_gather_object(out, value)
        return out

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def close(self) -> None:
        if self.distributed and dist.is_initialized():
            dist.destroy_process_group()
