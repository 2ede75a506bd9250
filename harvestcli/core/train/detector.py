"""The training loop: `train(config, callback=...)` -> run folder with weights/{best,last}.pt, metrics.csv,
metrics.json and args.yaml (train.run_folder). Resumes bit-for-bit; runs under torchrun as
DistributedDataParallel (train.distributed).

Each epoch: the learning rate of train.schedule (Adam, `lr` decayed by `lr_decay` per epoch or by a half cosine,
after a linear warm-up), the training losses, then on the validation images the metrics of
`harvestcli.core.metrics` (train.validate; thesis per-image F1, pooled F1, precision, recall at `conf_thr`;
AP50/AP; best F1 over thresholds). The best epoch by validation `f1` is `weights/best.pt` (for DaSNet-v1's M2,
among the epochs after detection-only training; without validation, the last epoch). With `ema` the moving average
of the weights (train.ema) is what is validated and what best.pt/last.pt hold as their model; last.pt keeps the
optimiser's own weights beside it (`train_weights`) to resume from.

Start (`init`, train.config.resolve_init): None (the default) warm-starts LedNet and DaSNet-v2 with the LW-net
backbone at width 1 from the bundled detector or segmenter, and trains anything else from scratch; "none" trains
from scratch; "bundled" or a checkpoint path starts from those weights (train.start). The resolved value is what
the run saves. DaSNet-v1/v2 (`--model dasnet-*`) plug their data, freezing, loss and validation in as a
`train.segmenter.SegTask`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from harvestcli.core.errors import InputError, ModelError
from harvestcli.core.nn.checkpoint import model_from_checkpoint
from harvestcli.core.nn.data.detection import AugmentConfig, TrainDataset, collate, epoch_order, samples_from_dataset
from harvestcli.core.nn.device import resolve_device
from harvestcli.core.nn.losses.detection import LossConfig, yolo_loss
from harvestcli.core.nn.modeling.model import ModelConfig, count_parameters
from harvestcli.core.train import plots
from harvestcli.core.train.config import TrainConfig, resolve_init, restore_resumed
from harvestcli.core.train.data import prepare_data
from harvestcli.core.train.distributed import barrier, destroy_process_group, dist_env, init_process_group, mean_losses
from harvestcli.core.train.ema import WeightAverage, swapped_in
from harvestcli.core.train.run_folder import CSV_COLUMNS, write_args, write_epoch
from harvestcli.core.train.schedule import lr_at, warmup_steps
from harvestcli.core.train.start import start_model
from harvestcli.core.train.state import rng_state, seed_all, set_rng_state
from harvestcli.core.train.summary import EpochFigures, TrainSummary
from harvestcli.core.train.validate import validate

Callback = Callable[[dict[str, Any]], None]


def train(config: TrainConfig, *, resume: bool = False, callback: Callback | None = None) -> dict[str, Any]:
    """Train (or resume) into `config.out`; returns its summary (`TrainSummary.as_dict()`). Under torchrun
    (WORLD_SIZE > 1) every process calls this; rank 0 writes the outputs."""
    rank, world, local_rank = dist_env()
    out = Path(config.out)
    last_path, best_path = out / "weights" / "last.pt", out / "weights" / "best.pt"
    if resume:  # `config` as given (resume_config: the saved one with the user's changes); its defaults the run's
        ckpt = restore_resumed(config, last_path)
    else:
        ckpt = None
        config.init = resolve_init(config)
    if config.val_imgsz is None:
        config.val_imgsz = config.imgsz
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device, local_rank=local_rank)
    dist = world > 1
    if dist:
        init_process_group(device)
    seed_all(config.seed)
    cb = callback if rank == 0 else None
    task = None
    if config.model != "lednet":  # DaSNet-v1/v2: its data, freezing, loss and validation (train.segmenter)
        from harvestcli.core.train.segmenter import SegTask

        task = SegTask(config)
    columns = CSV_COLUMNS + (task.csv_columns if task else ())

    train_ds, val_ds = prepare_data(config)
    train_samples = task.samples(train_ds) if task else samples_from_dataset(train_ds, category_ids=config.category_ids)
    if config.max_train_images:
        train_samples = train_samples[: config.max_train_images]
    if not train_samples:
        raise InputError(config.data[0], "no training images")
    val_samples = samples_from_dataset(val_ds, category_ids=config.category_ids) if val_ds else []
    aug = AugmentConfig(min_visible=config.min_visible, mosaic_p=config.mosaic,
                        mosaic_epochs=max(0, config.epochs - config.close_mosaic))

    average: WeightAverage | None = None
    average_state: dict[str, torch.Tensor] | None = None
    if ckpt is not None:
        model_config: ModelConfig = ckpt["model_config"]
        model = model_from_checkpoint(ckpt, path=last_path)
        if "train_weights" in ckpt:  # with --ema last.pt's model is the average; training goes on from these
            average_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            model.load_state_dict(ckpt["train_weights"])
    else:
        model_config, model = start_model(config, task=task, train_samples=train_samples, aug=aug, cb=cb)
    model = model.to(device).to(memory_format=torch.channels_last)
    if config.ema:
        average = WeightAverage(model, decay=config.ema, state=average_state,
                                updates=int(ckpt["ema_updates"]) if ckpt is not None and average_state else 0)
    net: torch.nn.Module = model
    if dist:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                                        find_unused_parameters=task is not None)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    start_epoch, step = 0, 0
    rows: list[dict[str, Any]] = []
    best_f1, best_epoch = -1.0, None
    best_pred = None  # the best epoch's validation predictions, for the pictures at the end (train.plots)
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        start_epoch, step = int(ckpt["epoch"]), int(ckpt["step"])
        hist = json.loads(ckpt["metrics"])
        rows, best_f1, best_epoch = hist["rows"], hist["best_f1"], hist["best_epoch"]
        set_rng_state(ckpt["rng"])
    loss_cfg = LossConfig(alpha=config.alpha, beta=config.beta, gamma=config.gamma, neg_form=config.neg_form,
                          box_weight=config.box_weight)
    if task:
        loss_cfg = task.loss_config()
        dataset = task.dataset(train_samples, imgsz=config.imgsz, seed=config.seed)
    else:
        dataset = TrainDataset(train_samples, imgsz=config.imgsz, seed=config.seed, aug=aug)
    per_rank = len(dataset) // world
    n_batches = max(1, per_rank // config.batch) if per_rank >= config.batch else 1
    # a run saved before the warm-up scaled to the run resumes with its fixed `warmup_iters`
    warmup = (int(ckpt.get("warmup_steps", config.warmup_iters)) if ckpt is not None else
              warmup_steps(config, batches=n_batches))
    if rank == 0:
        write_args(out, config, resume=resume, world=world, model_config=model_config)
    if cb:
        cb({"event": "start", "epochs": config.epochs, "start_epoch": start_epoch, "batches": n_batches,
            "train_images": len(train_samples), "val_images": len(val_samples), "device": str(device),
            "world_size": world, "parameters": count_parameters(model)})
    for epoch in range(start_epoch, config.epochs):
        t0 = time.monotonic()
        net.train()
        if task:
            task.begin_epoch(model, epoch)
        dataset.set_epoch(epoch)
        order = epoch_order(len(dataset), seed=config.seed, epoch=epoch)[rank * per_rank:(rank + 1) * per_rank]
        sampler = [order[i * config.batch:(i + 1) * config.batch] for i in range(n_batches)]
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=config.workers,
                                             collate_fn=task.collate if task else collate,
                                             pin_memory=device.type == "cuda")
        sums = {"loss": 0.0, **{k: 0.0 for k in (task.loss_keys if task else ("box", "obj", "cls"))}}
        for bi, (imgs, targets) in enumerate(loader):
            lr = lr_at(config, epoch=epoch, step=step, warmup=warmup)
            for g in opt.param_groups:
                g["lr"] = lr
            x = imgs.to(device, non_blocking=True).float().contiguous(memory_format=torch.channels_last)
            if config.amp == "bf16":
                with torch.autocast(device.type, dtype=torch.bfloat16):
                    raw = net(x)
            else:
                raw = net(x)
            if task:
                loss, parts = task.loss(raw, targets, model=model, model_config=model_config, loss_config=loss_cfg)
            else:
                loss, parts = yolo_loss([r.float() for r in raw], targets.to(device), anchors=model_config.anchors,
                                        strides=model_config.strides, config=loss_cfg)
            if not torch.isfinite(loss):
                raise ModelError(f"training diverged at epoch {epoch + 1}, batch {bi + 1} (loss {float(loss)}); "
                                 "try a lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            if average is not None:
                average.update(model)
            step += 1
            sums["loss"] += float(loss.detach())
            for k in sums:
                if k != "loss":
                    sums[k] += parts[k]
            if cb:
                cb({"event": "batch", "epoch": epoch + 1, "batch": bi + 1, "batches": n_batches,
                    "loss": float(loss.detach()), "lr": lr})
        means = {k: v / n_batches for k, v in sums.items()}
        if dist:
            means = mean_losses(means, world=world, device=device)
        train_s = time.monotonic() - t0
        row: dict[str, Any] = {"epoch": epoch + 1, "lr": lr_at(config, epoch=epoch, step=step - 1, warmup=warmup),
                               "loss": means["loss"], "loss_box": means["box"], "loss_obj": means["obj"],
                               "loss_cls": means["cls"], "train_s": round(train_s, 2)}
        if task:
            row.update({"loss_mask": means["mask"], "loss_sem": means["sem"]})
        if rank == 0:
            t1 = time.monotonic()
            keep: dict[str, Any] = {}
            with swapped_in(model, average) as judged:  # with --ema the average is validated and released
                if task:
                    metrics = (task.validate(judged, gt=val_ds, model_config=model_config, callback=cb, keep=keep)
                               if val_samples else {})
                    row.update({k: metrics.get(k) for k in task.metric_keys})
                else:
                    metrics = validate(judged, gt=val_ds, samples=val_samples, model_config=model_config,
                                       config=config, callback=cb, keep=keep) if val_samples else {}
            row.update({k: metrics.get(k) for k in ("f1", "precision", "recall", "f1_pooled", "ap50", "ap",
                                                    "best_f1", "best_conf", "iou_box")})
            row["val_s"] = round(time.monotonic() - t1, 2)
            rows.append(row)
            f1 = row.get("f1")
            best_row = next((r for r in rows if r["epoch"] == best_epoch), None)
            improved = _improves(row, best_row, task=task)
            if improved:
                best_f1, best_epoch = (f1 if f1 is not None else -1.0), epoch + 1
                best_pred = keep.get("pred")
            state = (average.state() if average is not None else
                     {k: v.detach().clone() for k, v in model.state_dict().items()})
            extra = {"optimizer": opt.state_dict(), "epoch": epoch + 1, "step": step, "rng": rng_state(),
                     "warmup_steps": warmup,
                     **({"train_weights": {k: v.detach().clone() for k, v in model.state_dict().items()},
                         "ema_updates": average.updates} if average is not None else {}),
                     "train_config": json.dumps(asdict(config), sort_keys=True),
                     "metrics": json.dumps({"rows": rows, "best_f1": best_f1, "best_epoch": best_epoch})}
            write_epoch(out, config=config, model_config=model_config, state=state, extra=extra, epoch=epoch + 1,
                        improved=improved, rows=rows, best_epoch=best_epoch, columns=columns)
            plots.write_results(out, rows, best_epoch=best_epoch, dasnet=task is not None)
            if cb:
                cb({"event": "epoch", "row": row, "best_epoch": best_epoch, "epochs": config.epochs})
        else:
            rows.append(row)
        if dist:
            barrier()
    pictures = None
    if rank == 0:  # results.png each epoch; at the end the validation set's pictures with the best weights
        pictures = plots.final_plots(model, best_pred=best_pred, best_path=best_path, gt=val_ds, samples=val_samples,
                                     model_config=model_config, config=config, task=task)
    figures = None
    if rows:
        last_row = rows[-1]
        figures = EpochFigures(loss=last_row.get("loss"), f1=last_row.get("f1"), ap50=last_row.get("ap50"),
                               best_f1=best_f1 if best_f1 >= 0 else None)
    if dist:
        destroy_process_group()
    return TrainSummary(out=str(out), epochs=config.epochs, best_epoch=best_epoch, best=str(best_path),
                        last=str(last_path), train_images=len(train_samples), val_images=len(val_samples),
                        world_size=world, plots=pictures, figures=figures).as_dict()


def _improves(row: dict[str, Any], best_row: dict[str, Any] | None, *, task: Any) -> bool:
    """Whether this epoch's row replaces the best one: higher validation F1 (or the task's `best_key`: the mask
    IoU with --mask-only, whose boxes do not change; without validation, every later epoch). With a task that
    limits which epochs may be best (DaSNet-v1 M2: only the segmentation phase, where detection is frozen so F1
    ties), the first eligible epoch replaces an ineligible best, and a tie goes to the task's tie-break
    (segmentation mIoU)."""
    if best_row is None:
        return True
    eligible = task.best_eligible(row["epoch"]) if task else True
    best_eligible = task.best_eligible(best_row["epoch"]) if task else True
    if eligible != best_eligible:
        return eligible
    key = getattr(task, "best_key", "f1") if task else "f1"
    f1, best = row.get(key), best_row.get(key)
    if f1 is None:
        return best is None  # a run without validation: best.pt follows the last epoch (nothing to choose by)
    if best is None or f1 > best:
        return True
    tie_break = getattr(task, "tie_break", None)
    return f1 == best and tie_break is not None and tie_break(row) > tie_break(best_row)
