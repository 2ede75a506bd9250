"""Semantic-segmentation metrics from `semantic/` PNGs (0 background, 1 apple, 2 branch).

Per-class IoU = TP / (TP + FP + FN) over the pixels of all images together (the usual pooled definition,
as Cityscapes/DeepLab report it); `miou` is the mean over the classes whose IoU is defined (a class absent
from both ground truth and prediction everywhere has no IoU). A ground-truth pixel of value 255 is ignored.
An image in the ground truth without a prediction counts as predicted all background.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Dataset

CLASSES: tuple[str, ...] = ("background", "apple", "branch")
IGNORE = 255


def read_semantic_png(path: Path, *, size_wh: tuple[int, int], ground_truth: bool) -> np.ndarray:
    """A (H, W) uint8 class map, validated: single channel, the image's size, values 0/1/2 (GT also 255)."""
    from harvestcli.core.io.images import decode_image_bytes

    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file (listed as 'semantic_file')") from None
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror or err}") from None
    mask = decode_image_bytes(data, source=path, unchanged=True)
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise InputError(path, f"semantic mask must be a single-channel 8-bit PNG, got shape {mask.shape} {mask.dtype}")
    if (mask.shape[1], mask.shape[0]) != tuple(size_wh):
        raise InputError(path, f"semantic mask is {mask.shape[1]}x{mask.shape[0]} but its image is "
                         f"{size_wh[0]}x{size_wh[1]}")
    values = np.unique(mask)
    allowed = {0, 1, 2, IGNORE} if ground_truth else {0, 1, 2}
    bad = [int(v) for v in values if int(v) not in allowed]
    if bad:
        extra = ", 255 ignore" if ground_truth else ""
        raise InputError(path, f"holds class value(s) {bad[:5]}; expected 0 background, 1 apple, 2 branch{extra}")
    return mask


def confusion(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """3x3 pixel confusion matrix [gt class, predicted class], GT 255 ignored."""
    valid = gt != IGNORE
    idx = gt[valid].astype(np.int64) * 3 + pred[valid].astype(np.int64)
    return np.bincount(idx, minlength=9).reshape(3, 3)


def iou_from_confusion(cm: np.ndarray) -> list[float | None]:
    tp = np.diag(cm).astype(np.float64)
    den = cm.sum(axis=0) + cm.sum(axis=1) - tp
    return [float(tp[c] / den[c]) if den[c] > 0 else None for c in range(3)]


def _mean(values: Sequence[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


@dataclass
class SemanticResult:
    metrics: dict[str, Any]
    per_image: list[dict[str, Any]]


def _semantic_path(ds: Dataset, index: int, *, path: Path) -> Path:
    im = ds.images[index]
    rel = im.extra.get("semantic_file")
    if not isinstance(rel, str) or not rel:
        raise InputError(path, f"images[{index}]: no 'semantic_file' for {im.file_name!r} (needed by --task semantic)")
    root = ds.root if ds.root is not None else path.parent
    return root / rel


def evaluate_semantic(gt: Dataset, pred: Dataset, *, gt_path: Path, pred_path: Path,
                      pred_index: dict[str, int], progress: ProgressFn | None = None) -> SemanticResult:
    """Per-class IoU over all GT images; `pred_index` maps a GT file_name to its index in `pred.images`.
    `progress` wraps the per-image loop (see `core.progress`)."""
    total = np.zeros((3, 3), dtype=np.int64)
    rows = []
    for i, im in enumerate(tracked(gt.images, progress=progress, stage="scoring")):
        g = read_semantic_png(_semantic_path(gt, i, path=gt_path), size_wh=(im.width, im.height), ground_truth=True)
        j = pred_index.get(im.file_name)
        if j is None:
            p = np.zeros_like(g)
        else:
            p = read_semantic_png(_semantic_path(pred, j, path=pred_path), size_wh=(im.width, im.height),
                                  ground_truth=False)
        cm = confusion(g, p)
        total += cm
        ious = iou_from_confusion(cm)
        n = int(cm.sum())
        rows.append({
            "file_name": im.file_name, "image_id": im.id, "predicted": j is not None,
            **{f"iou_{name}": ious[c] for c, name in enumerate(CLASSES)},
            "miou": _mean(ious), "pixel_acc": float(np.trace(cm) / n) if n else None,
        })
    ious = iou_from_confusion(total)
    n = int(total.sum())
    metrics: dict[str, Any] = {f"iou_{name}": ious[c] for c, name in enumerate(CLASSES)}
    metrics["miou"] = _mean(ious)
    metrics["pixel_acc"] = float(np.trace(total) / n) if n else None
    metrics["n_pixels"] = n
    return SemanticResult(metrics=metrics, per_image=rows)
