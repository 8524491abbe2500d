"""Several processes training one run (``torchrun``): the process group and each one's device.

Each process trains on its share of every batch inside ``DistributedDataParallel``; rank 0 alone
fills the feature cache first, writes checkpoints and the log.
"""

from __future__ import annotations

import os

import torch


class Distributed:
    """torchrun's process group, when there is one (WORLD_SIZE > 1)."""

    def __init__(self, device: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.active = self.world > 1
        if self.active and not torch.distributed.is_initialized():
            backend = "nccl" if device.startswith("cuda") else "gloo"
            torch.distributed.init_process_group(backend=backend)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.active:
            torch.distributed.barrier()

    def wrap(self, model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
        """``model`` inside ``DistributedDataParallel`` when there are several processes, else itself."""
        if not self.active:
            return model
        return torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )

    def mean(self, value: torch.Tensor) -> torch.Tensor:
        if self.active:
            value = value.clone()
            torch.distributed.all_reduce(value)
            value /= self.world
        return value


def device_for(name: str, dist: Distributed) -> torch.device:
    """The torch device of ``train.device`` for this process (its local GPU under torchrun)."""
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} asked for, but torch sees no CUDA device here")
        if dist.active and name == "cuda":
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device(name)
