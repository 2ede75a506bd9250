"""The torch device a command runs on, from `--device auto|cpu|cuda[:N]`."""

from __future__ import annotations

from typing import TYPE_CHECKING

from harvestcli.core.errors import UsageError

if TYPE_CHECKING:
    import torch


def resolve_device(name: str, *, local_rank: int = 0) -> torch.device:
    """torch.device for auto/cpu/cuda[:N]; plain `cuda` is this process's GPU under torchrun (`local_rank`).
    UsageError when CUDA is asked for and absent."""
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device is available (use --device cpu or auto)")
        return torch.device(f"cuda:{local_rank}") if name == "cuda" else torch.device(name)
    return torch.device("cpu")
