"""Evaluation metrics on records: detection/instance (P/R/F1, IoU, COCO AP equal to pycocotools), semantic
(per-class IoU) and fruit models (centre/orientation accuracy). Pure functions; no printing.

Start at `evaluate.evaluate` (what `harvest evaluate` calls). `matching`: IoU and greedy matching; `detection`:
P/R/F1 and confidence curves from the matches; `coco_ap`: AP; `semantic`, `fruits`: the other tasks; `keys`:
pairing prediction keys with ground-truth keys; `bins`: the `--by` bins; `plots`: the curves as pictures."""

from harvestcli.core.metrics.detection import (
    box_iou_xywh,
    coco_ap,
    conf_curves,
    counts_at,
    greedy_match,
    match_images,
    prf,
    summarise_counts,
)
from harvestcli.core.metrics.evaluate import Evaluation, evaluate, evaluate_detection, load_predictions

__all__ = [
    "Evaluation",
    "box_iou_xywh",
    "coco_ap",
    "conf_curves",
    "counts_at",
    "evaluate",
    "evaluate_detection",
    "greedy_match",
    "load_predictions",
    "match_images",
    "prf",
    "summarise_counts",
]
