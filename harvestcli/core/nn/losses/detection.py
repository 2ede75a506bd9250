"""YOLOv3 losses with the thesis's focal objectness.

Target assignment (YOLOv3): each ground-truth box goes to the one anchor (of all 6, 2 per level) whose shape
best matches it (IoU of widths/heights), on that level, at the cell holding its centre. Predictions that are
not positives but whose decoded box overlaps any ground truth of the image by IoU > `ignore_iou` are ignored
(no objectness loss); every other prediction is a negative.

Terms (each summed and divided by the batch size, as YOLOv3):
- box: `1 - GIoU(decoded box, ground truth)` over positives, times `box_weight` (the decoding is in
  `postprocess`);
- class: binary cross-entropy of the class logits against one-hot targets over positives, times `cls_weight`;
- objectness, p = sigmoid(logit): positives `-alpha * (1 - p)**gamma * log p`; negatives
  `beta * p**2` (neg_form "square": LedNet, alpha=1, beta=0.5, gamma=2) or `-beta * p**gamma * log(1 - p)`
  (neg_form "focal": DaSNet-v2, alpha=8), times `obj_weight`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from harvestcli.core.nn.postprocess import box_iou, decode_level, split_level

NEG_FORMS = ("square", "focal")


@dataclass(kw_only=True)
class LossConfig:
    alpha: float = 1.0
    beta: float = 0.5
    gamma: float = 2.0
    neg_form: str = "square"
    ignore_iou: float = 0.5
    box_weight: float = 2.0
    obj_weight: float = 1.0
    cls_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.neg_form not in NEG_FORMS:
            raise ValueError(f"neg_form must be one of {', '.join(NEG_FORMS)}, got {self.neg_form!r}")


def focal_objectness(logits: torch.Tensor, *, positive: torch.Tensor, negative: torch.Tensor, alpha: float,
                     beta: float, gamma: float, neg_form: str = "square") -> tuple[torch.Tensor, torch.Tensor]:
    """(sum over positives, sum over negatives) of the objectness focal loss; masks are boolean like `logits`."""
    x = logits.float()
    p = x.sigmoid()
    pos = -alpha * (1 - p[positive]) ** gamma * F.logsigmoid(x[positive])
    if neg_form == "square":
        neg = beta * p[negative] ** 2
    elif neg_form == "focal":
        neg = -beta * p[negative] ** gamma * F.logsigmoid(-x[negative])
    else:
        raise ValueError(f"neg_form must be one of {', '.join(NEG_FORMS)}, got {neg_form!r}")
    return pos.sum(), neg.sum()


def giou(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Generalised IoU of paired xyxy boxes (N, 4) -> (N,)."""
    lt = torch.maximum(a[:, :2], b[:, :2])
    rb = torch.minimum(a[:, 2:], b[:, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a + area_b - inter + eps
    iou = inter / union
    clt = torch.minimum(a[:, :2], b[:, :2])
    crb = torch.maximum(a[:, 2:], b[:, 2:])
    c = (crb - clt).clamp(min=0)
    carea = c[:, 0] * c[:, 1] + eps
    return iou - (carea - union) / carea


def wh_iou(wh_a: torch.Tensor, wh_b: torch.Tensor) -> torch.Tensor:
    """IoU (N, M) of boxes with the same centre, from widths/heights (N, 2) and (M, 2)."""
    inter = torch.minimum(wh_a[:, None, 0], wh_b[None, :, 0]) * torch.minimum(wh_a[:, None, 1], wh_b[None, :, 1])
    union = (wh_a[:, 0] * wh_a[:, 1])[:, None] + (wh_b[:, 0] * wh_b[:, 1])[None, :] - inter
    return inter / union.clamp(min=1e-12)


@dataclass
class Assignment:
    """Positives of one level: image index, anchor, cell row/column, and the ground truth row of `targets`."""

    b: torch.Tensor
    a: torch.Tensor
    gy: torch.Tensor
    gx: torch.Tensor
    t: torch.Tensor


def assign_targets(targets: torch.Tensor, *, anchors: Sequence[Sequence[Sequence[float]]], strides: Sequence[int],
                   grid_sizes: Sequence[tuple[int, int]]) -> list[Assignment]:
    """YOLOv3 assignment of `targets` (M, 6) = [image, class, x1, y1, x2, y2] (input pixels) to one anchor
    each; returns one `Assignment` per level."""
    dev = targets.device
    anc = torch.tensor([a for lvl in anchors for a in lvl], dtype=torch.float32, device=dev)  # (L*A, 2)
    n_a = len(anchors[0])
    wh = (targets[:, 4:6] - targets[:, 2:4]).float()
    best = wh_iou(wh, anc).argmax(1) if len(targets) else torch.zeros(0, dtype=torch.long, device=dev)
    cxy = (targets[:, 2:4] + targets[:, 4:6]).float() / 2
    out = []
    for lvl, (s, (h, w)) in enumerate(zip(strides, grid_sizes)):
        idx = torch.nonzero(best // n_a == lvl).flatten()
        g = (cxy[idx] / s).floor().long()
        gx = g[:, 0].clamp(0, w - 1)
        gy = g[:, 1].clamp(0, h - 1)
        out.append(Assignment(b=targets[idx, 0].long(), a=best[idx] % n_a, gy=gy, gx=gx, t=idx))
    return out


def yolo_loss(raw: Sequence[torch.Tensor], targets: torch.Tensor, *, anchors: Sequence[Sequence[Sequence[float]]],
              strides: Sequence[int], config: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss (a scalar to backpropagate) and its parts as floats: box, obj, cls, n_pos."""
    bsz = raw[0].shape[0]
    dev = raw[0].device
    targets = targets.to(dev)
    levels = [split_level(r.float(), num_anchors=len(a)) for r, a in zip(raw, anchors)]
    grid_sizes = [(p.shape[2], p.shape[3]) for p in levels]
    assigned = assign_targets(targets, anchors=anchors, strides=strides, grid_sizes=grid_sizes)
    gt_boxes = targets[:, 2:6].float()
    gt_img = targets[:, 0].long()
    l_box = torch.zeros((), device=dev)
    l_cls = torch.zeros((), device=dev)
    l_obj = torch.zeros((), device=dev)
    n_pos = 0
    for p, anc, s, asg in zip(levels, anchors, strides, assigned):
        anc_t = torch.as_tensor(anc, dtype=torch.float32, device=dev)
        boxes = decode_level(p, anchors=anc_t, stride=int(s))  # (B, A, H, W, 4)
        positive = torch.zeros(p.shape[:4], dtype=torch.bool, device=dev)
        positive[asg.b, asg.a, asg.gy, asg.gx] = True
        with torch.no_grad():
            ignore = torch.zeros_like(positive)
            for i in range(bsz):
                g = gt_boxes[gt_img == i]
                if len(g):
                    ignore[i] = (box_iou(boxes[i].reshape(-1, 4).detach(), g).max(1).values
                                 > config.ignore_iou).view(positive.shape[1:])
        negative = ~positive & ~ignore
        pos_sum, neg_sum = focal_objectness(p[..., 4], positive=positive, negative=negative, alpha=config.alpha,
                                            beta=config.beta, gamma=config.gamma, neg_form=config.neg_form)
        l_obj = l_obj + pos_sum + neg_sum
        if len(asg.t):
            pb = boxes[asg.b, asg.a, asg.gy, asg.gx]
            l_box = l_box + (1 - giou(pb, gt_boxes[asg.t])).sum()
            logits = p[asg.b, asg.a, asg.gy, asg.gx][:, 5:]
            onehot = F.one_hot(targets[asg.t, 1].long(), logits.shape[1]).float()
            l_cls = l_cls + F.binary_cross_entropy_with_logits(logits, onehot, reduction="sum")
            n_pos += len(asg.t)
    l_box, l_obj, l_cls = (l_box * config.box_weight / bsz, l_obj * config.obj_weight / bsz,
                           l_cls * config.cls_weight / bsz)
    total = l_box + l_obj + l_cls
    return total, {"box": float(l_box.detach()), "obj": float(l_obj.detach()), "cls": float(l_cls.detach()),
                   "n_pos": n_pos}
