"""`harvest train`'s one call into core: the run folder claimed, the settings made (a new run's, or on --resume
the run's saved ones with those given again), then the training loop (`train.detector.train`)."""

from __future__ import annotations

import os
from collections.abc import Callable, Set
from pathlib import Path
from typing import Any

from harvestcli.core.cores import usable_cores
from harvestcli.core.paths import claim_output_dir
from harvestcli.core.train import detector
from harvestcli.core.train.config import TrainConfig, resume_config
from harvestcli.core.train.distributed import dist_env

OnChange = Callable[[str, Any, Any], None]  # (TrainConfig field, saved value, new value)


def run_train(settings: dict[str, Any], *, resume: bool, overwrite: bool, given: Set[str] = frozenset(),
              callback: detector.Callback | None = None, on_change: OnChange | None = None) -> dict[str, Any]:
    """Train into `settings["out"]` (TrainConfig fields; `workers` None: this process's share of the usable cores
    among torchrun's on this machine). With `resume`, only the fields named in `given` (those the user gave again)
    replace the run's saved settings; `on_change` hears each change first (rank 0). Returns `train`'s summary."""
    settings = dict(settings)
    if settings.get("workers") is None:  # each of torchrun's processes on this machine gets its share of the cores
        settings["workers"] = max(1, usable_cores() // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", 1))))
    out = Path(settings["out"])
    # a wrong-kind output, or one holding an earlier run, fails now, not after loading the data and training
    claim_output_dir(out, "train", resume=resume, overwrite=overwrite, resumable=True)
    if resume:  # the run's saved settings, but for those given again on the command line
        config, changes = resume_config(out, {k: v for k, v in settings.items() if k in given})
        rank = dist_env()[0]
        for name, old, new in changes if rank == 0 and on_change else ():
            on_change(name, old, new)
    else:
        config = TrainConfig(**settings)
    return detector.train(config, resume=resume, callback=callback)
