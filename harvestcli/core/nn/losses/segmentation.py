"""DaSNet losses: each term only where its labels exist.

- detection (box, objectness, class): `nn.losses.yolo_loss` on every image (every sample has box labels;
  DaSNet-v2 uses the focal objectness with α=8, β=0.5, γ=2 and `-β p^γ log(1-p)` negatives);
- instance masks (DaSNet-v2): binary cross-entropy between the shared decoder's mask, reconstructed from each
  positive cell's embedding (the one anchor/cell YOLOv3 assigns the object to; a box-reading decoder also samples
  the box's pixels), and the target resampled into the same box, over the objects whose mask is known
  (`mask_valid`); summed over objects and divided by the batch size. The box is the one the network itself
  predicts at that cell (detached; the ground-truth box where that one overlaps it less than `min_iou`), scaled
  by the decoder's `box_scale`: at inference the mask is decoded from a detected box, and a decoder that only
  ever saw ground-truth boxes cannot correct one that is off (measured: mean mask IoU 0.842 with the detected
  boxes, 0.890 with the ground-truth boxes, same embeddings); with `mask_lovasz` > 0, that weight times each
  object's Lovasz hinge (Berman et al. 2018: the convex surrogate of 1 - IoU) is added to its BCE, so the
  decoder is trained on the figure it is judged by (the thresholded mask's IoU) and not on per-pixel error alone;
- semantics: pixel cross-entropy (mean over labelled pixels, 255 ignored) over the images with a semantic map
  (`has_semantic`); v1 learns background/apple/branch, v2's branch head background/branch (apple pixels count
  as background there).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

from harvestcli.core.nn.losses.detection import LossConfig, assign_targets, yolo_loss
from harvestcli.core.nn.modeling.mask_head import decode_masks, gather_embeddings, mask_boxes, resample_box_masks
from harvestcli.core.nn.postprocess import box_iou, decode_cells, split_level

IGNORE = 255


@dataclass(kw_only=True)
class SegLossConfig:
    det: LossConfig = field(default_factory=LossConfig)
    mask_weight: float = 1.0
    mask_lovasz: float = 0.0  # weight of each object's Lovasz hinge, added to its mask BCE
    # False: the decoder reads the ground-truth boxes, as runs made before `mask_box_scale` did (SegTask.loss
    # keeps those runs, resumed, on their own recipe)
    mask_on_predicted_boxes: bool = True
    sem_weight: float = 2.0
    branch_only: bool = False  # v2's branch head: targets 2 -> 1, everything else labelled -> 0


def semantic_targets(semantic: torch.Tensor, *, branch_only: bool) -> torch.Tensor:
    """(B, H, W) int64 class targets for the semantic head (255 stays ignore)."""
    if not branch_only:
        return semantic
    out = (semantic == 2).long()
    return torch.where(semantic == IGNORE, torch.full_like(out, IGNORE), out)


def lovasz_hinge(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """(n,) Lovasz hinge of each row: `logits` (n, p) against binary `labels` (n, p); 0 when every pixel is on
    the right side with a margin of 1 (a row without foreground: its largest error).

    The errors 1 - logit * sign, sorted in decreasing order, weighted by the steps of the Jaccard loss along that
    order (the Lovasz extension of 1 - IoU)."""
    logits = logits.float()  # the cumulative pixel counts are not exact in bf16
    labels = labels.to(logits.dtype)
    errors = 1.0 - logits * (2.0 * labels - 1.0)
    errors_sorted, order = torch.sort(errors, dim=1, descending=True)
    gt_sorted = torch.gather(labels, 1, order)
    n_fg = gt_sorted.sum(1, keepdim=True)
    intersection = n_fg - gt_sorted.cumsum(1)
    union = n_fg + (1.0 - gt_sorted).cumsum(1)
    jaccard = 1.0 - intersection / union  # union >= 1 from the first pixel on
    steps = torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], 1)
    return (F.relu(errors_sorted) * steps).sum(1)


def mask_loss(out, labels: dict[str, torch.Tensor], *, decoder: torch.nn.Module, anchors, strides,
              predicted_boxes: bool = True, min_iou: float = 0.5, lovasz: float = 0.0) -> tuple[torch.Tensor, int]:
    """(sum over objects with masks of the mean pixel BCE [+ `lovasz` x the object's Lovasz hinge], number of
    such objects)."""
    dev = out.det[0].device
    targets = labels["targets"].to(dev)
    # a zero that is still part of the graph: with --mask-only this term is the whole loss, and a batch without
    # a masked object (a crop that missed every apple) must still be able to step
    zero = out.mask_embed[0].sum() * 0.0 if out.mask_embed else torch.zeros((), device=dev)
    if not len(targets) or not out.mask_embed:
        return zero, 0
    n_a = len(anchors[0])
    grid_sizes = [(r.shape[2], r.shape[3]) for r in out.det]
    assigned = assign_targets(targets, anchors=anchors, strides=strides, grid_sizes=grid_sizes)
    valid = labels["mask_valid"].to(dev)
    zs, ts, pbs = [], [], []
    for lvl, asg in enumerate(assigned):
        keep = valid[asg.t]
        if not keep.any():
            continue
        b, a, gy, gx = asg.b[keep], asg.a[keep], asg.gy[keep], asg.gx[keep]
        zs.append(gather_embeddings(out.mask_embed, level=lvl, b=b, a=a, gy=gy, gx=gx, num_anchors=n_a))
        ts.append(asg.t[keep])
        if predicted_boxes:
            cells = split_level(out.det[lvl].detach().float(), num_anchors=n_a)[b, a, gy, gx]
            anc = torch.as_tensor(anchors[lvl], dtype=torch.float32, device=dev)[a]
            pbs.append(decode_cells(cells, gx=gx, gy=gy, anchor_wh=anc, stride=int(strides[lvl])))
    if not zs:
        return zero, 0
    z = torch.cat(zs).float()
    t = torch.cat(ts)
    gt = targets[t, 2:6].float()
    boxes = gt
    if predicted_boxes:
        pb = torch.cat(pbs)
        boxes = torch.where((box_iou(pb, gt).diagonal() >= min_iou)[:, None], pb, gt)
    boxes = mask_boxes(boxes, scale=float(getattr(decoder, "box_scale", 1.0)))
    logits = decode_masks(decoder, z, mask_maps=tuple(getattr(out, "mask_maps", ())), image_index=targets[t, 0].long(),
                          boxes=boxes)
    target = labels["masks"].to(dev)[t].float()  # relative to the ground-truth box
    if boxes is not gt:
        target = resample_box_masks(target, src_boxes=gt, dst_boxes=boxes)
    logits = logits.float()
    per_obj = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean((1, 2))
    if lovasz:
        n = len(t)
        per_obj = per_obj + lovasz * lovasz_hinge(logits.reshape(n, -1), (target.reshape(n, -1) >= 0.5).float())
    return per_obj.sum(), int(len(t))


def semantic_loss(out, labels: dict[str, torch.Tensor], *, branch_only: bool) -> torch.Tensor:
    has = labels["has_semantic"].to(out.semantic.device)
    if not has.any():
        return torch.zeros((), device=out.semantic.device)
    tgt = semantic_targets(labels["semantic"].to(out.semantic.device)[has], branch_only=branch_only)
    logits = out.semantic[has].float()
    if not (tgt != IGNORE).any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits, tgt, ignore_index=IGNORE)


def dasnet_loss(out, labels: dict[str, torch.Tensor], *, decoder: torch.nn.Module | None, anchors, strides,
                config: SegLossConfig, detection: bool = True, segmentation: bool = True,
                semantics: bool = True) -> tuple[torch.Tensor, dict[str, Any]]:
    """Total loss and its parts (box, obj, cls, mask, sem, n_pos, n_mask); `detection`/`segmentation` switch the
    task's terms off (schedule M2), `semantics` the semantic term alone (`--mask-only`)."""
    dev = out.det[0].device
    labels = {k: v.to(dev) for k, v in labels.items()}
    bsz = out.det[0].shape[0]
    total = torch.zeros((), device=dev)
    parts: dict[str, Any] = {"box": 0.0, "obj": 0.0, "cls": 0.0, "mask": 0.0, "sem": 0.0, "n_pos": 0, "n_mask": 0}
    if detection:
        l_det, dp = yolo_loss([r.float() for r in out.det], labels["targets"], anchors=anchors, strides=strides,
                              config=config.det)
        total = total + l_det
        parts.update({k: dp[k] for k in ("box", "obj", "cls", "n_pos")})
    if segmentation:
        if decoder is not None:
            s, n = mask_loss(out, labels, decoder=decoder, anchors=anchors, strides=strides,
                             predicted_boxes=config.mask_on_predicted_boxes, lovasz=config.mask_lovasz)
            l_mask = s * config.mask_weight / bsz
            total = total + l_mask
            parts["mask"], parts["n_mask"] = float(l_mask.detach()), n
        if semantics:
            l_sem = semantic_loss(out, labels, branch_only=config.branch_only) * config.sem_weight
            total = total + l_sem
            parts["sem"] = float(l_sem.detach())
    return total, parts
