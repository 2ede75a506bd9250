"""The run folder `harvest train` writes, rank 0 only, each file atomically: weights/last.pt every epoch (the
whole training state), weights/best.pt on a better epoch, weights/epochNNN.pt with --keep-epochs, metrics.csv
(one row per epoch), metrics.json (the best epoch's figures) and args.yaml (the settings, once per start)."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harvestcli.core.atomic import write_json, write_text, write_yaml
from harvestcli.core.nn.checkpoint import save_checkpoint

if TYPE_CHECKING:
    import torch

    from harvestcli.core.nn.modeling.model import ModelConfig
    from harvestcli.core.train.config import TrainConfig

# metrics.csv: the columns of every run; DaSNet appends its own (train.segmenter.EXTRA_COLUMNS)
CSV_COLUMNS = ("epoch", "lr", "loss", "loss_box", "loss_obj", "loss_cls", "f1", "precision", "recall", "f1_pooled",
               "ap50", "ap", "best_f1", "best_conf", "iou_box", "train_s", "val_s")


def epoch_weights_path(out: str | Path, epoch: int) -> Path:
    """Where `--keep-epochs` keeps epoch `epoch`'s (1-based) weights."""
    return Path(out) / "weights" / f"epoch{epoch:03d}.pt"


def write_args(out: Path, config: TrainConfig, *, resume: bool, world: int, model_config: ModelConfig) -> None:
    """OUT/args.yaml: the run's settings as it starts (or resumes), its process count and model config."""
    out.mkdir(parents=True, exist_ok=True)
    write_yaml(out / "args.yaml", {**asdict(config), "resume": resume, "world_size": world,
                                   "model_config": json.loads(model_config.to_json())})


def write_epoch(out: Path, *, config: TrainConfig, model_config: ModelConfig, state: dict[str, torch.Tensor],
                extra: dict[str, Any], epoch: int, improved: bool, rows: list[dict[str, Any]], best_epoch: int,
                columns: tuple[str, ...]) -> None:
    """After epoch `epoch` (1-based): its checkpoints (`state`, the training state `extra`), metrics.csv and
    metrics.json."""
    last_path, best_path = out / "weights" / "last.pt", out / "weights" / "best.pt"
    save_checkpoint(last_path, model_config=model_config, model_state=state, extra=extra)
    if improved:
        save_checkpoint(best_path, model_config=model_config, model_state=state, extra=extra)
    if config.keep_epochs:
        save_checkpoint(epoch_weights_path(out, epoch), model_config=model_config, model_state=state,
                        extra=extra)
    write_csv(out / "metrics.csv", rows, columns=columns)
    best_row = next(r for r in rows if r["epoch"] == best_epoch)
    write_json(out / "metrics.json", metrics_json(best_row, rows, config=config, columns=columns), indent=2)


def write_csv(path: Path, rows: list[dict[str, Any]], *, columns: tuple[str, ...] = CSV_COLUMNS) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r[k]))
                    for k in columns})
    write_text(path, buf.getvalue())


def metrics_json(best_row: dict[str, Any], rows: list[dict[str, Any]], *, config: TrainConfig,
                  columns: tuple[str, ...] = CSV_COLUMNS) -> dict[str, Any]:
    out = {k: best_row.get(k) for k in columns if k not in ("train_s", "val_s")}
    out.update({"best_epoch": best_row["epoch"], "epochs_done": len(rows), "iou_thr": config.iou_thr,
                "conf_thr": config.conf_thr, "max_dets": config.max_dets,
                "val_imgsz": config.val_imgsz or config.imgsz, "imgsz": config.imgsz})
    del out["epoch"]
    return out
