"""Turning raw head outputs into boxes: decode, score threshold, NMS. Pure functions apart from the model.

Box parameterisation (per level of stride s, anchor (aw, ah), cell (cx, cy), raw t = (tx, ty, tw, th)):
    x = (2 * sigmoid(tx) - 0.5 + cx) * s,   y = (2 * sigmoid(ty) - 0.5 + cy) * s
    w = aw * (2 * sigmoid(tw)) ** 2,         h = ah * (2 * sigmoid(th)) ** 2
(YOLOv3's grid + anchor scheme with the bounded sigmoid form of YOLOv5: a centre may move half a cell outside
its cell and a size ranges over (0, 4) x its anchor, which keeps the GIoU loss free of exp() blow-ups.)
Scores are sigmoid(objectness) * sigmoid(class logit); boxes are xyxy in input pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def _grid(h: int, w: int, *, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    gy, gx = torch.meshgrid(torch.arange(h, device=device, dtype=dtype), torch.arange(w, device=device, dtype=dtype),
                            indexing="ij")
    return gx, gy


def split_level(raw: torch.Tensor, *, num_anchors: int = 2) -> torch.Tensor:
    """(B, A*(5+C), H, W) -> (B, A, H, W, 5+C)."""
    b, ch, h, w = raw.shape
    return raw.view(b, num_anchors, ch // num_anchors, h, w).permute(0, 1, 3, 4, 2)


def decode_level(p: torch.Tensor, *, anchors: torch.Tensor, stride: int) -> torch.Tensor:
    """Boxes xyxy (B, A, H, W, 4) in input pixels from split raw outputs `p` (B, A, H, W, 5+C) and
    `anchors` (A, 2) pixels."""
    _, a, h, w, _ = p.shape
    gx, gy = _grid(h, w, device=p.device, dtype=p.dtype)
    return _boxes(p[..., :4].sigmoid(), gx=gx, gy=gy, aw=anchors[:, 0].view(1, a, 1, 1).to(p),
                  ah=anchors[:, 1].view(1, a, 1, 1).to(p), stride=stride)


def decode_cells(p: torch.Tensor, *, gx: torch.Tensor, gy: torch.Tensor, anchor_wh: torch.Tensor,
                 stride: int) -> torch.Tensor:
    """Boxes xyxy (N, 4) in input pixels of N single cells: raw outputs `p` (N, 5+C) at cell columns `gx`,
    rows `gy` (N,) with anchors `anchor_wh` (N, 2) pixels; what `decode_level` gives at those cells."""
    p = p.float()
    return _boxes(p[:, :4].sigmoid(), gx=gx.to(p), gy=gy.to(p), aw=anchor_wh[:, 0].to(p), ah=anchor_wh[:, 1].to(p),
                  stride=stride)


def _boxes(s: torch.Tensor, *, gx, gy, aw, ah, stride: int) -> torch.Tensor:
    """YOLOv5-style box decoding of the sigmoids `s` (..., 4) (all arguments broadcast)."""
    cx = (s[..., 0] * 2 - 0.5 + gx) * stride
    cy = (s[..., 1] * 2 - 0.5 + gy) * stride
    bw = aw * (s[..., 2] * 2) ** 2
    bh = ah * (s[..., 3] * 2) ** 2
    return torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], -1)


def encode_boxes(boxes_xyxy: torch.Tensor, *, anchor_wh: torch.Tensor, stride: int,
                 cell_xy: torch.Tensor) -> torch.Tensor:
    """The raw (tx, ty, tw, th) that `decode_level` maps to `boxes_xyxy` (N, 4) at cells `cell_xy` (N, 2) and
    anchors `anchor_wh` (N, 2); the inverse of decoding (boxes must be representable: centre within
    (-0.5, 1.5) cells of its cell, size within (0, 4) x anchor)."""
    cx = (boxes_xyxy[:, 0] + boxes_xyxy[:, 2]) / 2
    cy = (boxes_xyxy[:, 1] + boxes_xyxy[:, 3]) / 2
    w = boxes_xyxy[:, 2] - boxes_xyxy[:, 0]
    h = boxes_xyxy[:, 3] - boxes_xyxy[:, 1]
    sx = (cx / stride - cell_xy[:, 0] + 0.5) / 2
    sy = (cy / stride - cell_xy[:, 1] + 0.5) / 2
    sw = torch.sqrt(w / anchor_wh[:, 0]) / 2
    sh = torch.sqrt(h / anchor_wh[:, 1]) / 2
    s = torch.stack([sx, sy, sw, sh], -1)
    return torch.logit(s)


def decode(raw: Sequence[torch.Tensor], *, anchors: Sequence[Sequence[Sequence[float]]],
           strides: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All levels: boxes (B, N, 4) xyxy, scores (B, N) and labels (B, N) (best class, 0-based)."""
    boxes, scores, labels = [], [], []
    for r, anc, s in zip(raw, anchors, strides):
        p = split_level(r.float(), num_anchors=len(anc))
        b = p.shape[0]
        bx = decode_level(p, anchors=torch.as_tensor(anc, dtype=torch.float32), stride=int(s))
        obj = p[..., 4].sigmoid()
        cls_p, cls_i = p[..., 5:].sigmoid().max(-1)
        boxes.append(bx.reshape(b, -1, 4))
        scores.append((obj * cls_p).reshape(b, -1))
        labels.append(cls_i.reshape(b, -1))
    return torch.cat(boxes, 1), torch.cat(scores, 1), torch.cat(labels, 1)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU matrix (N, M) of xyxy boxes."""
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def nms(boxes: torch.Tensor, scores: torch.Tensor, *, iou_thr: float) -> torch.Tensor:
    """Greedy NMS: indices of the kept boxes, by descending score (ties: lower index first).

    Box i (in score order) is kept iff no kept box before it overlaps it by more than `iou_thr`. The overlap
    matrix is computed at once (vectorised); the greedy walk then costs one row operation per kept box.
    (`core.label.centres.nms`, the C-RCNN labeller's, stays on cv2.dnn.NMSBoxes: that one drops boxes scoring
    exactly its threshold 0 and computes overlaps in float64 on OpenCV's rectangles, so its keep lists differ
    at the edges, and the classical labeller needs no torch.)
    """
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.sort(scores, descending=True, stable=True).indices
    b = boxes[order]
    over = (box_iou(b, b) > iou_thr).cpu().numpy()
    n = len(b)
    removed = np.zeros(n, dtype=bool)
    keep = []
    for i in range(n):
        if removed[i]:
            continue
        keep.append(i)
        removed |= over[i]
    return order[torch.as_tensor(keep, dtype=torch.long, device=order.device)]


def batched_nms(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, *, iou_thr: float) -> torch.Tensor:
    """NMS within each label (boxes of different labels never suppress each other)."""
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    offset = labels.to(boxes) * (boxes.max() - boxes.min() + 1)
    return nms(boxes + offset[:, None], scores, iou_thr=iou_thr)


def postprocess(raw: Sequence[torch.Tensor], *, anchors: Sequence[Sequence[Sequence[float]]], strides: Sequence[int],
                conf_thr: float = 0.5, iou_thr: float = 0.45, max_det: int = 300,
                pre_nms_topk: int = 1000) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Per image: (boxes (n, 4) xyxy input pixels, scores (n,), labels (n,) 0-based), best first."""
    boxes, scores, labels = decode(raw, anchors=anchors, strides=strides)
    out = []
    for bx, sc, lb in zip(boxes, scores, labels):
        m = sc >= conf_thr
        bx, sc, lb = bx[m], sc[m], lb[m]
        if len(sc) > pre_nms_topk:
            top = torch.topk(sc, pre_nms_topk).indices
            bx, sc, lb = bx[top], sc[top], lb[top]
        keep = batched_nms(bx, sc, lb, iou_thr=iou_thr)[:max_det]
        out.append((bx[keep], sc[keep], lb[keep]))
    return out
