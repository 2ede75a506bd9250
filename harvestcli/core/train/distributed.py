"""Training under `torchrun` as DistributedDataParallel: every process runs the same loop on its share of each
epoch's batches; rank 0 validates and writes the run folder. The process group is nccl on CUDA, else gloo."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

REDUCED_LOSSES = ("loss", "box", "obj", "cls")  # the epoch's mean losses every rank's row shares


def dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def init_process_group(device: torch.device) -> None:
    import torch
    import torch.distributed as tdist

    if not tdist.is_initialized():
        tdist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)


def mean_losses(means: dict[str, Any], *, world: int, device: torch.device) -> dict[str, Any]:
    """The epoch's mean losses (REDUCED_LOSSES) averaged over the ranks."""
    import torch
    import torch.distributed as tdist

    t = torch.tensor([means[k] for k in REDUCED_LOSSES], dtype=torch.float64, device=device)
    tdist.all_reduce(t)
    return dict(zip(REDUCED_LOSSES, (t / world).tolist()))


def barrier() -> None:
    import torch.distributed as tdist

    tdist.barrier()


def destroy_process_group() -> None:
    import torch.distributed as tdist

    tdist.destroy_process_group()
