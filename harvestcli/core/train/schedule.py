"""The learning-rate schedule: Adam at `lr` with a linear warm-up over the first `warmup_steps` steps, then per
epoch either the thesis's decay (`lr_decay` after every epoch, `lr_schedule` "exp") or a half cosine from `lr`
down to COSINE_FLOOR x `lr` at the last epoch ("cos", as Ultralytics' cos_lr). A pure function of (epoch, step,
warm-up length, epochs), so a resumed run needs only its counters and the warm-up length it saved."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from harvestcli.core.train.config import TrainConfig

WARMUP_EPOCHS = 3  # the warm-up spans at most this many epochs' steps (Ultralytics' warmup_epochs) ...
WARMUP_SHARE = 0.1  # ... and at most this share of the run's steps
COSINE_FLOOR = 0.01  # "cos": the last epoch's share of `lr` (Ultralytics' lrf)


def warmup_steps(config: TrainConfig, *, batches: int) -> int:
    """The linear warm-up's length in optimiser steps: `warmup_iters`, but no more than WARMUP_EPOCHS epochs nor
    WARMUP_SHARE of the run (a fixed 100 steps is 50 epochs of a 20-image set at 2 batches each, whose learning
    rate then peaks at a fraction of `lr` while the decay has already begun)."""
    return max(0, min(config.warmup_iters, WARMUP_EPOCHS * batches, int(WARMUP_SHARE * config.epochs * batches)))


def lr_at(config: TrainConfig, *, epoch: int, step: int, warmup: int | None = None) -> float:
    """The learning rate of step `step` (0-based, counted over the run) in epoch `epoch`; `warmup` steps of
    linear warm-up (default `warmup_iters`)."""
    warmup = config.warmup_iters if warmup is None else warmup
    warm = min(1.0, 0.1 + 0.9 * (step + 1) / warmup) if warmup > 0 else 1.0
    if config.lr_schedule == "cos":
        last = max(1, config.epochs - 1)
        share = COSINE_FLOOR + (1 - COSINE_FLOOR) * 0.5 * (1 + math.cos(math.pi * min(epoch, last) / last))
    else:
        share = config.lr_decay ** epoch
    return config.lr * share * warm
