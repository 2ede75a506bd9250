"""COCO AP, exactly pycocotools' numbers (computed by faster-coco-eval): the records as pycocotools sees them,
the accumulated precision array, and the `_summarize` reading of it (see `detection`'s module docstring for the
max_dets convention).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from harvestcli.core.metrics.matching import rle_bytes
from harvestcli.core.records import Dataset


def max_dets_list(max_dets: int) -> list[int]:
    """COCO's maxDets list for a given cap: 1, 10, 100 as far as they are below it, then the cap."""
    if max_dets < 1:
        raise ValueError(f"max_dets must be >= 1, got {max_dets}")
    return sorted({m for m in (1, 10, 100) if m < max_dets} | {int(max_dets)})


def coco_dicts(gt: Dataset, pred: Dataset, *, with_masks: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """GT and prediction dicts as pycocotools sees them after `COCO(gt)` and `gt.loadRes(results)`.

    GT ids are renumbered 1..n (pycocotools treats an annotation id 0 as "unmatched"); a GT `area` comes from
    the file, else the mask area, else the box area (what `save_coco` writes); a prediction's area is its box
    area and its iscrowd 0, exactly as `loadRes` sets them.
    """
    from pycocotools import mask as mask_utils

    images = [{"id": im.id, "width": im.width, "height": im.height, "file_name": im.file_name} for im in gt.images]
    categories = [{"id": c["id"], "name": c.get("name", str(c["id"]))} for c in gt.categories]
    g_anns = []
    for i, a in enumerate(gt.annotations):
        if "area" in a.extra:
            area = float(a.extra["area"])
        elif a.rle is not None:
            area = float(mask_utils.area(rle_bytes(a.rle)))
        else:
            area = a.bbox_xywh[2] * a.bbox_xywh[3]
        d = {"id": i + 1, "image_id": a.image_id, "category_id": a.category_id, "bbox": list(a.bbox_xywh),
             "area": area, "iscrowd": int(a.iscrowd)}
        if with_masks:
            d["segmentation"] = rle_bytes(a.rle)
        g_anns.append(d)
    d_anns = []
    for i, a in enumerate(pred.annotations):
        x, y, w, h = a.bbox_xywh
        d = {"id": i + 1, "image_id": a.image_id, "category_id": a.category_id, "bbox": [x, y, w, h],
             "area": w * h, "iscrowd": 0, "score": float(a.score if a.score is not None else 1.0)}
        if with_masks:
            d["segmentation"] = rle_bytes(a.rle)
        d_anns.append(d)
    return ({"images": images, "annotations": g_anns, "categories": categories},
            {"images": images, "annotations": d_anns, "categories": categories})


def coco_precision(gt_dict: dict[str, Any], dt_dict: dict[str, Any], *, iou_type: str, max_dets: int) -> tuple[np.ndarray, Any]:
    """COCOeval's accumulated `eval['precision']` [T, R, K, A, M] (faster-coco-eval) and its params."""
    import logging

    from faster_coco_eval import COCO, COCOeval_faster

    quiet = logging.getLogger("harvestcli.metrics.coco").debug
    g = COCO(gt_dict, print_function=quiet)
    d = COCO(dt_dict, print_function=quiet)
    ev = COCOeval_faster(g, d, iou_type, print_function=quiet)
    ev.params.maxDets = max_dets_list(max_dets)
    ev.evaluate()
    ev.accumulate()
    return np.asarray(ev.eval["precision"]), ev.params


def ap_from_precision(precision: np.ndarray, *, iou_thrs: np.ndarray, area_labels: Sequence[str],
                      max_dets: Sequence[int], max_det: int, suffix: str = "") -> dict[str, float | None]:
    """`ap`, `ap50`, `ap75`, `ap_small`, `ap_medium`, `ap_large` (+ suffix) as pycocotools' `_summarize`
    computes them, at `max_det`; None where pycocotools gives -1."""
    m = list(max_dets).index(max_det)
    thrs = np.asarray(iou_thrs)

    def _one(t: float | None, area: str) -> float | None:
        a = list(area_labels).index(area)
        s = precision[:, :, :, a, m] if t is None else precision[np.flatnonzero(np.isclose(thrs, t)), :, :, a, m]
        v = s[s > -1]
        return float(np.mean(v)) if v.size else None

    return {
        f"ap{suffix}": _one(None, "all"),
        f"ap50{suffix}": _one(0.5, "all"),
        f"ap75{suffix}": _one(0.75, "all"),
        f"ap_small{suffix}": _one(None, "small"),
        f"ap_medium{suffix}": _one(None, "medium"),
        f"ap_large{suffix}": _one(None, "large"),
    }


def coco_ap(gt: Dataset, pred: Dataset, *, max_dets: int = 300, masks: bool = False) -> dict[str, float | None]:
    """Box AP (and mask AP with `masks`, keys suffixed `_mask`), equal to pycocotools COCOeval."""
    out: dict[str, float | None] = {}
    gt_box, dt_box = coco_dicts(gt, pred, with_masks=False)
    prec, params = coco_precision(gt_box, dt_box, iou_type="bbox", max_dets=max_dets)
    out.update(ap_from_precision(prec, iou_thrs=params.iouThrs, area_labels=params.areaRngLbl,
                                 max_dets=params.maxDets, max_det=max_dets))
    if masks:
        gt_m, dt_m = coco_dicts(gt, pred, with_masks=True)
        prec, params = coco_precision(gt_m, dt_m, iou_type="segm", max_dets=max_dets)
        out.update(ap_from_precision(prec, iou_thrs=params.iouThrs, area_labels=params.areaRngLbl,
                                     max_dets=params.maxDets, max_det=max_dets, suffix="_mask"))
    return out

