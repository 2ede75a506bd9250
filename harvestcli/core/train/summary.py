"""What a training run did: `TrainSummary`, whose `as_dict()` is what `train()` returns and `harvest train --json`
prints (keys in this order; `plots` on rank 0 only, the figures once the run has an epoch)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class EpochFigures:
    """The last epoch's training loss and validation F1 and AP50 (None without validation), and the best epoch's
    validation F1 (None where no epoch had one)."""

    loss: float | None
    f1: float | None
    ap50: float | None
    best_f1: float | None


@dataclass(frozen=True, kw_only=True)
class TrainSummary:
    out: str  # the run folder
    epochs: int  # the run's epochs (all of them, on --resume)
    best_epoch: int | None  # 1-based; weights/best.pt
    best: str  # path of weights/best.pt
    last: str  # path of weights/last.pt
    train_images: int
    val_images: int
    world_size: int  # torchrun's processes
    plots: list[str] | None = None  # rank 0: the pictures written (train.plots); other ranks draw none
    figures: EpochFigures | None = None  # None before the run has an epoch

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"out": self.out, "epochs": self.epochs, "best_epoch": self.best_epoch,
                               "best": self.best, "last": self.last, "train_images": self.train_images,
                               "val_images": self.val_images, "world_size": self.world_size}
        if self.plots is not None:
            out["plots"] = self.plots
        if self.figures is not None:
            out.update(asdict(self.figures))
        return out
