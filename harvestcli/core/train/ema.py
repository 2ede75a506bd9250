"""An exponential moving average of the weights (Polyak averaging, as Ultralytics and timm validate and release
theirs): after every optimiser step `shadow = d * shadow + (1 - d) * weights` over the floating-point tensors of
the state dict (parameters and BatchNorm statistics; integer buffers are copied). The decay ramps up with the
step count, d = min(decay, (1 + n) / (10 + n)), so a run of a few dozen steps averages over its last few steps
instead of holding on to its random start (Ultralytics' ramp, 1 - exp(-n / 2000), would keep the raw weights
for the whole of a 3,000-step orchard run). Validation and weights/best.pt use the average; the optimiser keeps
stepping the raw weights, which last.pt saves beside the average so a resume continues bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


class WeightAverage:
    """The moving average of `model`'s state; `update(model)` after each step, `state()` for a copy."""

    def __init__(self, model: torch.nn.Module, *, decay: float, updates: int = 0,
                 state: dict[str, torch.Tensor] | None = None) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.updates = updates
        own = model.state_dict()
        source = state if state is not None else own
        self.shadow = {k: v.detach().clone().to(own[k].device) for k, v in source.items()}

    def current_decay(self) -> float:
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = self.current_decay()
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if s.dtype.is_floating_point:
                s.mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                s.copy_(v)

    def state(self) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.shadow.items()}

    def load_into(self, model: torch.nn.Module) -> None:
        model.load_state_dict(self.shadow)


@contextmanager
def swapped_in(model: torch.nn.Module, average: WeightAverage | None) -> Iterator[torch.nn.Module]:
    """`with swapped_in(model, average) as judged:` the model holds the average inside the block and its own
    weights again after it (validation of the average without a second model); no average: the model as it is."""
    if average is None:
        yield model
        return
    saved = {k: v.detach().clone() for k, v in model.state_dict().items()}
    average.load_into(model)
    try:
        yield model
    finally:
        model.load_state_dict(saved)
