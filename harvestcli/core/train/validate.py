"""Validation of a detector each epoch (rank 0): its predictions on the validation images, letterboxed to
`val_imgsz`, scored with `harvestcli.core.metrics` (thesis per-image F1, pooled F1, precision, recall at `conf_thr`;
AP50/AP; best F1 over thresholds). DaSNet's validation is `train.segmenter.validate_segmentation`."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from harvestcli.core.nn.inference import predict_samples, predictions_dataset

if TYPE_CHECKING:
    import torch

    from harvestcli.core.nn.data.detection import Sample
    from harvestcli.core.nn.modeling.model import ModelConfig
    from harvestcli.core.records import Dataset
    from harvestcli.core.train.config import TrainConfig

Callback = Callable[[dict[str, Any]], None]


def validate(model: torch.nn.Module, *, gt: Dataset, samples: list[Sample], model_config: ModelConfig,
             config: TrainConfig, callback: Callback | None = None, keep: dict | None = None) -> dict[str, Any]:
    """Metrics of `model` on the validation images (rank 0 only); `keep` gets the predictions ("pred")."""
    from harvestcli.core.metrics import evaluate_detection

    def on_batch(i: int, n: int) -> None:
        if callback:
            callback({"event": "val_batch", "batch": i, "batches": n})

    dets = predict_samples(model, samples, config=model_config, imgsz=config.val_imgsz or config.imgsz,
                           batch=config.batch, conf_thr=config.val_conf, iou_thr=config.nms_iou,
                           max_det=config.max_dets, workers=config.workers, amp=config.amp, on_batch=on_batch)
    pred = predictions_dataset(gt, samples, dets, category_ids=model_config.category_ids)
    if keep is not None:
        keep["pred"] = pred
    ev = evaluate_detection(gt, pred, iou_thr=config.iou_thr, conf_thr=config.conf_thr, max_dets=config.max_dets)
    return dict(ev.metrics)
