"""Detection and instance-segmentation metrics on `Dataset`s: greedy matching, per-image and pooled P/R/F1,
IoU of matched pairs, the F1-vs-confidence curve, and COCO AP (exactly pycocotools' numbers, computed by
faster-coco-eval).

The matching lives in `metrics.matching`, COCO AP in `metrics.coco_ap`; this module reads P/R/F1, IoU and the
curves from the matches, and re-exports both (`from harvestcli.core.metrics import detection as det` reaches all).

Conventions (the thesis's F1 is "computed per image and averaged over images"; its test images all hold
fruit, so it is silent on empty images; these rules agree with it wherever it is defined):

- Matching is per image and per category, greedy by score (stable, highest first, as pycocotools): each
  prediction with score >= conf takes the unmatched ground-truth box with the highest IoU, when that IoU is
  >= iou. A prediction left unmatched that overlaps a crowd (`iscrowd`) region by >= iou (intersection over
  the prediction's area, as pycocotools) is ignored; crowd regions are never counted as misses.
- Per image: P = TP / n_pred, R = TP / n_gt, F1 = 2TP / (2TP + FP + FN) (= 2PR / (P + R) where both exist).
  A value whose denominator is 0 is undefined and left out of the average: P on an image without
  predictions, R on an image without ground truth, F1 on an image with neither. So an image with no fruit and
  no prediction is skipped (it can neither help nor hurt, exactly as in the pooled F1); an image with no fruit
  but a false positive has F1 = 0; an image whose fruit were all missed has R = F1 = 0. Undefined averages
  (nothing to average) are None.
- Pooled: the same formulas over the sums of TP, FP, FN over all images.
- `iou_box`: mean box IoU over all matched (TP) pairs at (iou, conf); `iou_mask`: mean mask IoU of the same
  pairs (the instances the detector found), for the segment task.
- F1 is computed on every prediction with score >= conf; `max_dets` caps detections per image only for AP.
- AP: COCO's 101-point interpolated AP, read from `eval['precision']` at the `max_dets` index (pycocotools'
  `summarize()` prints its first line at maxDets=100 whatever `params.maxDets` holds). Where pycocotools gives
  -1 (no ground truth in any category, or area range) the value is None.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvestcli.core.metrics.coco_ap import ap_from_precision, coco_ap, coco_dicts, coco_precision, max_dets_list
from harvestcli.core.metrics.matching import ImageMatches, box_iou_xywh, greedy_match, mask_iou, match_images, rle_bytes
from harvestcli.core.progress import ProgressFn, tracked

CONF_GRID = np.round(np.linspace(0.0, 1.0, 101), 10)

__all__ = [
    "CONF_GRID", "ConfCurves", "ImageCounts", "ImageMatches", "ap_from_precision", "box_iou_xywh", "coco_ap",
    "coco_dicts", "coco_precision", "conf_curves", "counts_at", "gc_paused", "greedy_match", "mask_iou",
    "mask_pair_ious", "match_images", "max_dets_list", "operating_points", "pr_curves", "prf", "summarise_counts",
]


@contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while building ~100k small dicts/arrays (it would rescan them all,
    several times, for nothing: they hold no cycles); restores the previous state."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _ratio(num: float, den: float) -> float | None:
    return float(num) / float(den) if den > 0 else None


def prf(tp: int, n_pred: int, n_gt: int) -> tuple[float | None, float | None, float | None]:
    """(precision, recall, F1) with None where the denominator is 0 (see the module's conventions)."""
    fp = n_pred - tp
    fn = n_gt - tp
    return _ratio(tp, n_pred), _ratio(tp, n_gt), _ratio(2 * tp, 2 * tp + fp + fn)


def _mean(values: Sequence[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


@dataclass
class ImageCounts:
    image_id: int
    file_name: str
    n_gt: int
    n_pred: int
    tp: int
    precision: float | None
    recall: float | None
    f1: float | None
    iou_sum: float
    mask_iou_sum: float = 0.0
    mask_iou_n: int = 0

    @property
    def fp(self) -> int:
        return self.n_pred - self.tp

    @property
    def fn(self) -> int:
        return self.n_gt - self.tp


def counts_at(matches: Sequence[ImageMatches], *, conf_thr: float) -> list[ImageCounts]:
    """Per-image TP/FP/FN and P/R/F1 for the predictions with score >= conf_thr."""
    out = []
    for m in matches:
        keep = (m.scores >= conf_thr) & ~m.ignored
        tp_mask = keep & m.tp
        tp = int(tp_mask.sum())
        n_pred = int(keep.sum())
        p, r, f = prf(tp, n_pred, m.n_gt)
        out.append(ImageCounts(image_id=m.image_id, file_name=m.file_name, n_gt=m.n_gt, n_pred=n_pred, tp=tp,
                               precision=p, recall=r, f1=f, iou_sum=float(m.match_iou[tp_mask].sum())))
    return out


def summarise_counts(rows: Sequence[ImageCounts]) -> dict[str, Any]:
    """Per-image means and pooled P/R/F1, and the mean IoU of matched pairs."""
    tp = sum(r.tp for r in rows)
    n_pred = sum(r.n_pred for r in rows)
    n_gt = sum(r.n_gt for r in rows)
    p, r, f = prf(tp, n_pred, n_gt)
    return {
        "f1": _mean([x.f1 for x in rows]),
        "precision": _mean([x.precision for x in rows]),
        "recall": _mean([x.recall for x in rows]),
        "f1_pooled": f,
        "precision_pooled": p,
        "recall_pooled": r,
        "iou_box": (sum(x.iou_sum for x in rows) / tp) if tp else None,
        "tp": tp,
        "fp": n_pred - tp,
        "fn": n_gt - tp,
        "n_gt": n_gt,
        "n_pred_conf": n_pred,
        "n_images_f1": sum(1 for x in rows if x.f1 is not None),
    }


def mask_pair_ious(matches: Sequence[ImageMatches], *, conf_thr: float,
                   progress: ProgressFn | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per image: (prediction positions, mask IoUs) of the box-matched pairs with score >= conf_thr.
    `progress` wraps the per-image loop (see `core.progress`)."""
    from pycocotools import mask as mask_utils

    out = []
    for m in tracked(matches, progress=progress, stage="mask IoU"):
        idx = np.flatnonzero((m.scores >= conf_thr) & m.tp)
        if len(idx) == 0:
            out.append((idx, np.zeros(0)))
            continue
        d = [rle_bytes(m.pred[i].rle) for i in idx]
        g = [rle_bytes(m.gt[m.match_gt[i]].rle) for i in idx]
        ious = np.asarray(mask_utils.iou(d, g, [0] * len(g)), dtype=np.float64).reshape(len(d), len(g))
        out.append((idx, np.diag(ious).copy()))
    return out


@dataclass
class ConfCurves:
    """Metrics as a function of the confidence threshold (`CONF_GRID`), and the pooled PR curve."""

    conf: np.ndarray
    f1: np.ndarray  # per-image mean F1 (NaN where undefined)
    precision: np.ndarray
    recall: np.ndarray
    f1_pooled: np.ndarray
    precision_pooled: np.ndarray
    recall_pooled: np.ndarray
    pr_curves: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # category -> (recall, precision)
    best_conf: float | None = None
    best_f1: float | None = None


def conf_curves(matches: Sequence[ImageMatches], *, grid: np.ndarray = CONF_GRID) -> ConfCurves:
    """Per-image-mean and pooled P/R/F1 at every threshold of `grid`, vectorised over images.

    The best threshold maximises the per-image mean F1 (the thesis's F1); ties go to the lower threshold.
    """
    n_img = len(matches)
    k = len(grid)
    n_gt = np.array([m.n_gt for m in matches], dtype=np.float64)
    img_idx = np.concatenate([np.full(int((~m.ignored).sum()), i) for i, m in enumerate(matches)] or [np.zeros(0)])
    scores = np.concatenate([m.scores[~m.ignored] for m in matches] or [np.zeros(0)])
    tps = np.concatenate([m.tp[~m.ignored] for m in matches] or [np.zeros(0, dtype=bool)])
    img_idx = img_idx.astype(np.int64)
    # A prediction counts at grid[j] for every j < passed (score >= grid[j]).
    passed = np.searchsorted(grid, scores, side="right")

    def _cum(weights: np.ndarray) -> np.ndarray:
        hist = np.bincount(img_idx * (k + 1) + passed, weights=weights, minlength=n_img * (k + 1))
        hist = hist.reshape(n_img, k + 1)
        return np.cumsum(hist[:, ::-1], axis=1)[:, ::-1][:, 1:]  # (n_img, k): count with passed > j

    n_pred = _cum(np.ones(len(scores)))
    tp = _cum(tps.astype(np.float64))
    fp = n_pred - tp
    fn = n_gt[:, None] - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        p_img = np.where(n_pred > 0, tp / n_pred, np.nan)
        r_img = np.where(n_gt[:, None] > 0, tp / n_gt[:, None], np.nan)
        den = 2 * tp + fp + fn
        f_img = np.where(den > 0, 2 * tp / den, np.nan)

    def _nanmean(a: np.ndarray) -> np.ndarray:
        valid = ~np.isnan(a)
        cnt = valid.sum(axis=0)
        s = np.where(valid, a, 0.0).sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)

    TP, NP, NG = tp.sum(axis=0), n_pred.sum(axis=0), n_gt.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        pp = np.where(NP > 0, TP / NP, np.nan)
        rp = np.where(NG > 0, TP / NG, np.nan) * np.ones(k)
        den = NP + NG  # = 2TP + FP + FN
        fpool = np.where(den > 0, 2 * TP / den, np.nan)
    f_mean = _nanmean(f_img)
    curves = ConfCurves(conf=np.asarray(grid, dtype=np.float64), f1=f_mean, precision=_nanmean(p_img),
                        recall=_nanmean(r_img), f1_pooled=fpool, precision_pooled=pp, recall_pooled=rp)
    if np.isfinite(f_mean).any():
        j = int(np.nanargmax(f_mean))
        curves.best_conf = float(grid[j])
        curves.best_f1 = float(f_mean[j])
    curves.pr_curves = pr_curves(matches)
    return curves


def pr_curves(matches: Sequence[ImageMatches]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Pooled precision-recall curve per category: all predictions ranked by score (recall, precision)."""
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    cats = set()
    for m in matches:
        cats.update(int(c) for c in m.category_ids)
        cats.update(a.category_id for a in m.gt)
    for cat in sorted(cats):
        n_gt = sum(sum(1 for a in m.gt if a.category_id == cat) for m in matches)
        sel = [((m.category_ids == cat) & ~m.ignored) for m in matches]
        scores = np.concatenate([m.scores[s] for m, s in zip(matches, sel)] or [np.zeros(0)])
        tps = np.concatenate([m.tp[s] for m, s in zip(matches, sel)] or [np.zeros(0, dtype=bool)])
        if n_gt == 0:
            continue
        order = np.argsort(-scores, kind="mergesort")
        ctp = np.cumsum(tps[order])
        n = np.arange(1, len(order) + 1)
        recall = ctp / n_gt
        precision = ctp / np.maximum(n, 1)
        out[cat] = (recall, precision)
    return out


def operating_points(matches: Sequence[ImageMatches], *, conf_thr: float) -> dict[int, tuple[float, float]]:
    """Per category with ground truth: pooled (recall, precision) at conf_thr (precision 1 with no prediction)."""
    tp: dict[int, int] = {}
    n_pred: dict[int, int] = {}
    n_gt: dict[int, int] = {}
    for m in matches:
        for a in m.gt:
            n_gt[a.category_id] = n_gt.get(a.category_id, 0) + 1
        keep = (m.scores >= conf_thr) & ~m.ignored
        for c, t in zip(m.category_ids[keep], m.tp[keep]):
            n_pred[int(c)] = n_pred.get(int(c), 0) + 1
            tp[int(c)] = tp.get(int(c), 0) + int(t)
    return {c: (tp.get(c, 0) / g, tp.get(c, 0) / n_pred[c] if n_pred.get(c) else 1.0) for c, g in n_gt.items()}

