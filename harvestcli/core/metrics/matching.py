"""Matching predictions to ground truth, per image and per category: box and mask IoU (pycocotools' formulas)
and the greedy, score-ordered one-to-one matching that P/R/F1, IoU and the PR curves (`detection`) are read from.

The rules (crowd regions, ties, categories) are those of `detection`'s module docstring.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Annotation, Dataset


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

    return float(mask_utils.iou([rle_bytes(pred_rle)], [rle_bytes(gt_rle)], [0])[0][0])


def rle_bytes(rle: dict[str, Any]) -> dict[str, Any]:
    counts = rle["counts"]
    return {"size": [int(v) for v in rle["size"]], "counts": counts.encode("ascii") if isinstance(counts, str) else counts}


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

