"""Detection and instance-segmentation metrics on `Dataset`s: greedy matching, per-image and pooled P/R/F1,
IoU of matched pairs, the F1-vs-confidence curve, and COCO AP (exactly pycocotools' numbers, computed by
faster-coco-eval).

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
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np

from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Annotation, Dataset

CONF_GRID = np.round(np.linspace(0.0, 1.0, 101), 10)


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


# -- IoU ----------------------------------------------------------------------------------------------------------

def _pair_iou(d: np.ndarray, g: np.ndarray, g_crowd: np.ndarray) -> np.ndarray:
    """IoU of paired boxes d[i], g[i] (`[x, y, w, h]`), pycocotools' formula; crowd: union = d's area."""
    iw = np.minimum(d[:, 0] + d[:, 2], g[:, 0] + g[:, 2]) - np.maximum(d[:, 0], g[:, 0])
    ih = np.minimum(d[:, 1] + d[:, 3], g[:, 1] + g[:, 3]) - np.maximum(d[:, 1], g[:, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    da = d[:, 2] * d[:, 3]
    union = np.where(g_crowd, da, da + g[:, 2] * g[:, 3] - inter)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def box_iou_xywh(pred_xywh: np.ndarray, gt_xywh: np.ndarray, *, gt_crowd: np.ndarray | None = None) -> np.ndarray:
    """IoU of every prediction with every ground-truth box, shape (N, M); boxes `[x, y, w, h]` in pixels.

    For crowd ground truth the union is the prediction's area (pycocotools' convention).
    """
    d = np.asarray(pred_xywh, dtype=np.float64).reshape(-1, 4)
    g = np.asarray(gt_xywh, dtype=np.float64).reshape(-1, 4)
    n, m = len(d), len(g)
    crowd = np.zeros(m, dtype=bool) if gt_crowd is None else np.asarray(gt_crowd, dtype=bool)
    return _pair_iou(np.repeat(d, m, axis=0), np.tile(g, (n, 1)), np.tile(crowd, n)).reshape(n, m)


def mask_iou(pred_rle: dict[str, Any], gt_rle: dict[str, Any]) -> float:
    """IoU of two COCO RLE masks of the same size."""
    from pycocotools import mask as mask_utils

    return float(mask_utils.iou([_rle_bytes(pred_rle)], [_rle_bytes(gt_rle)], [0])[0][0])


def _rle_bytes(rle: dict[str, Any]) -> dict[str, Any]:
    counts = rle["counts"]
    return {"size": [int(v) for v in rle["size"]], "counts": counts.encode("ascii") if isinstance(counts, str) else counts}


# -- matching -----------------------------------------------------------------------------------------------------

def greedy_match(ious: np.ndarray, *, iou_thr: float, gt_crowd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Greedy one-to-one matching; rows are predictions already sorted by descending score.

    Returns (match, match_iou): `match[i]` is the matched ground-truth column, -1 for a false positive, -2 for a
    prediction ignored because it lies on a crowd region; `match_iou[i]` the IoU of the match (0 otherwise).
    Ties in IoU go to the later column, as in pycocotools.
    """
    n, m = ious.shape
    match = np.full(n, -1, dtype=np.int64)
    match_iou = np.zeros(n)
    if n == 0 or m == 0:
        return match, match_iou
    crowd = np.zeros(m, dtype=bool) if gt_crowd is None else np.asarray(gt_crowd, dtype=bool)
    work = np.where(ious >= iou_thr, ious, -1.0)
    if crowd.any():
        crowd_hit = (work[:, crowd] >= 0).any(axis=1)
        work[:, crowd] = -1.0
    else:
        crowd_hit = np.zeros(n, dtype=bool)
    candidates = np.flatnonzero(work.max(axis=1) >= 0)
    rev = work[:, ::-1]  # a view: argmax on it picks the last of equal maxima, as pycocotools does
    if len(candidates):
        # The leading candidates whose first choices all differ take them; greedy goes on from the first clash.
        first_choice = rev[candidates].argmax(axis=1)
        _, first_seen = np.unique(first_choice, return_index=True)
        clash = np.ones(len(candidates), dtype=bool)
        clash[first_seen] = False
        c = int(np.argmax(clash)) if clash.any() else len(candidates)
        rows, cols = candidates[:c], m - 1 - first_choice[:c]
        match[rows] = cols
        match_iou[rows] = ious[rows, cols]
        work[:, cols] = -1.0
        for i in candidates[c:]:
            row = rev[i]
            j_rev = int(row.argmax())
            if row[j_rev] < 0:
                continue
            j = m - 1 - j_rev
            match[i] = j
            match_iou[i] = ious[i, j]
            work[:, j] = -1.0
    match[(match == -1) & crowd_hit] = -2
    return match, match_iou


@dataclass
class ImageMatches:
    """One image's predictions (sorted by descending score) after matching against its ground truth."""

    image_id: int
    file_name: str
    scores: np.ndarray  # (N,)
    tp: np.ndarray  # (N,) bool: matched
    ignored: np.ndarray  # (N,) bool: on a crowd region, neither TP nor FP
    match_iou: np.ndarray  # (N,) box IoU of the match
    match_gt: np.ndarray  # (N,) index into `gt`, -1 if unmatched
    pred: list[Annotation]  # in score order
    gt: list[Annotation]  # non-crowd ground truth of the image
    category_ids: np.ndarray  # (N,) category of each prediction

    @property
    def n_gt(self) -> int:
        return len(self.gt)


def match_images(gt: Dataset, pred: Dataset, *, iou_thr: float,
                 progress: ProgressFn | None = None) -> list[ImageMatches]:
    """Match every prediction of every GT image (all scores); `pred` uses GT's image ids. `progress` wraps the
    per-image loop (see `core.progress`).

    Because matching is greedy by score, the matches of the predictions with score >= c are the same whether
    or not lower-scored predictions exist, so one matching serves every confidence threshold. Categories are
    matched separately (a pair of different categories never matches).
    """
    if not 0.0 < iou_thr <= 1.0:
        raise ValueError(f"iou_thr must lie in (0, 1], got {iou_thr}")
    img_pos = {im.id: k for k, im in enumerate(gt.images)}
    n_img = len(gt.images)
    g_list, p_list = gt.annotations, pred.annotations
    g_img = np.array([img_pos.get(a.image_id, n_img) for a in g_list], dtype=np.int64)
    g_crowd = np.array([bool(a.iscrowd) for a in g_list], dtype=bool)
    g_cat = np.array([a.category_id for a in g_list], dtype=np.int64)
    g_box = np.array([a.bbox_xywh for a in g_list], dtype=np.float64).reshape(-1, 4)
    p_img = np.array([img_pos.get(a.image_id, n_img) for a in p_list], dtype=np.int64)
    p_cat = np.array([a.category_id for a in p_list], dtype=np.int64)
    p_box = np.array([a.bbox_xywh for a in p_list], dtype=np.float64).reshape(-1, 4)
    p_score = np.array([a.score if a.score is not None else 1.0 for a in p_list], dtype=np.float64)
    # GT: by image, regular before crowd, file order; predictions: by image, score descending, stable.
    g_order = np.lexsort((g_crowd, g_img))
    p_order = np.lexsort((-p_score, p_img))
    g_start = np.searchsorted(g_img[g_order], np.arange(n_img + 1))
    p_start = np.searchsorted(p_img[p_order], np.arange(n_img + 1))
    from pycocotools import mask as mask_utils

    out: list[ImageMatches] = []
    for k, im in enumerate(tracked(gt.images, progress=progress, stage="matching")):
        gs = g_order[g_start[k]:g_start[k + 1]]
        ps = p_order[p_start[k]:p_start[k + 1]]
        crowd = g_crowd[gs]
        n_reg = int((~crowd).sum())
        n = len(ps)
        match_gt = np.full(n, -1, dtype=np.int64)
        match_iou = np.zeros(n)
        ignored = np.zeros(n, dtype=bool)
        pc = p_cat[ps]
        if n and len(gs):
            gc = g_cat[gs]
            # pycocotools' own box IoU (C; crowd: union = the prediction's area), bit-identical to COCOeval's
            ious = np.asarray(mask_utils.iou(p_box[ps], g_box[gs], crowd.astype(np.uint8)), dtype=np.float64)
            if not (pc.min() == pc.max() == gc.min() == gc.max()):
                ious = np.where(pc[:, None] != gc[None, :], -1.0, ious)  # categories are matched separately
            m, miou = greedy_match(ious, iou_thr=iou_thr, gt_crowd=crowd)
            hit = m >= 0
            match_gt[hit] = m[hit]  # regular GT come first, so a column is an index into `regular`
            match_iou[hit] = miou[hit]
            ignored = m == -2
        out.append(ImageMatches(
            image_id=im.id, file_name=im.file_name, scores=p_score[ps], tp=match_gt >= 0, ignored=ignored,
            match_iou=match_iou, match_gt=match_gt, pred=[p_list[i] for i in ps],
            gt=[g_list[i] for i in gs[:n_reg]], category_ids=pc,
        ))
    return out


# -- P/R/F1 -------------------------------------------------------------------------------------------------------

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
        d = [_rle_bytes(m.pred[i].rle) for i in idx]
        g = [_rle_bytes(m.gt[m.match_gt[i]].rle) for i in idx]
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


# -- COCO AP ------------------------------------------------------------------------------------------------------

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
            area = float(mask_utils.area(_rle_bytes(a.rle)))
        else:
            area = a.bbox_xywh[2] * a.bbox_xywh[3]
        d = {"id": i + 1, "image_id": a.image_id, "category_id": a.category_id, "bbox": list(a.bbox_xywh),
             "area": area, "iscrowd": int(a.iscrowd)}
        if with_masks:
            d["segmentation"] = _rle_bytes(a.rle)
        g_anns.append(d)
    d_anns = []
    for i, a in enumerate(pred.annotations):
        x, y, w, h = a.bbox_xywh
        d = {"id": i + 1, "image_id": a.image_id, "category_id": a.category_id, "bbox": [x, y, w, h],
             "area": w * h, "iscrowd": 0, "score": float(a.score if a.score is not None else 1.0)}
        if with_masks:
            d["segmentation"] = _rle_bytes(a.rle)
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
