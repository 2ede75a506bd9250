"""The labeller's figures through the project's evaluator (`harvestcli.core.metrics`): no metric code of its own.

Used by `--fit` (the score threshold that maximises the mean per-image F1 on the seed images) and by
`benchmarks/label_bench.py`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from harvestcli.core.records import CATEGORIES, Annotation, Dataset, ImageEntry

THRESHOLD_GRID = np.round(np.arange(0.0, 0.96, 0.05), 2)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of xyxy boxes (core.metrics' pycocotools-equal IoU)."""
    from harvestcli.core.metrics import box_iou_xywh

    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    to_xywh = lambda x: np.concatenate([x[:, :2], x[:, 2:] - x[:, :2]], axis=1)  # noqa: E731
    return box_iou_xywh(to_xywh(a), to_xywh(b))


def boxes_dataset(boxes_xyxy: Sequence[np.ndarray], *, scores: Sequence[np.ndarray] | None = None,
                  sizes_wh: Sequence[tuple[int, int]], file_names: Sequence[str] | None = None) -> Dataset:
    """A Dataset of one image per entry (ids 1..N, file names `i.png` unless given) holding the boxes (and scores)."""
    images, anns = [], []
    for i, (boxes, (w, h)) in enumerate(zip(boxes_xyxy, sizes_wh)):
        name = f"{i}.png" if file_names is None else file_names[i]
        images.append(ImageEntry(id=i + 1, file_name=name, width=int(w), height=int(h)))
        sc = None if scores is None else scores[i]
        for j, (x0, y0, x1, y1) in enumerate(np.asarray(boxes, np.float64).reshape(-1, 4)):
            anns.append(Annotation(id=len(anns) + 1, image_id=i + 1, category_id=1,
                                   bbox_xywh=(x0, y0, max(0.0, x1 - x0), max(0.0, y1 - y0)),
                                   score=None if sc is None else float(sc[j])))
    return Dataset(images=images, annotations=anns, categories=[dict(CATEGORIES[0])])


def detection_metrics(pred_boxes: Sequence[np.ndarray], pred_scores: Sequence[np.ndarray],
                      gt_boxes: Sequence[np.ndarray], *, sizes_wh: Sequence[tuple[int, int]], conf_thr: float,
                      iou_thr: float = 0.5) -> dict[str, Any]:
    """core.metrics' detection figures (per-image and pooled P/R/F1, iou_box, best_conf...) at `conf_thr`."""
    from harvestcli.core.metrics import evaluate_detection

    gt = boxes_dataset(gt_boxes, sizes_wh=sizes_wh)
    pred = boxes_dataset(pred_boxes, scores=pred_scores, sizes_wh=sizes_wh)
    return evaluate_detection(gt, pred, iou_thr=iou_thr, conf_thr=conf_thr).metrics


def best_threshold(pred_boxes: Sequence[np.ndarray], pred_scores: Sequence[np.ndarray],
                   gt_boxes: Sequence[np.ndarray], *, sizes_wh: Sequence[tuple[int, int]],
                   grid: np.ndarray = THRESHOLD_GRID, iou_thr: float = 0.5) -> tuple[float, float]:
    """(score threshold of `grid` with the best mean per-image F1, that F1); ties go to the lower threshold."""
    from harvestcli.core.metrics import conf_curves, match_images

    gt = boxes_dataset(gt_boxes, sizes_wh=sizes_wh)
    pred = boxes_dataset(pred_boxes, scores=pred_scores, sizes_wh=sizes_wh)
    curves = conf_curves(match_images(gt, pred, iou_thr=iou_thr), grid=np.asarray(grid, np.float64))
    if curves.best_conf is None:
        return float(grid[0]), 0.0
    return float(curves.best_conf), float(curves.best_f1)
