"""DaSNet losses: each term only where its labels exist.

- detection (box, objectness, class): `nn.losses.yolo_loss` on every image (every sample has box labels;
  DaSNet-v2 uses the focal objectness with α=8, β=0.5, γ=2 and `-β p^γ log(1-p)` negatives);
- instance masks (DaSNet-v2): binary cross-entropy between the shared decoder's mask, reconstructed from each
  positive cell's embedding (the one anchor/cell YOLOv3 assigns the object to; a box-reading decoder also samples
  the ground-truth box's pixels), and the box-relative target,
  over the objects whose mask is known (`mask_valid`); summed over objects and divided by the batch size;
- semantics: pixel cross-entropy (mean over labelled pixels, 255 ignored) over the images with a semantic map
  (`has_semantic`); v1 learns background/apple/branch, v2's branch head background/branch (apple pixels count
  as background there).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

from harvestcli.core.nn.losses import LossConfig, assign_targets, yolo_loss
from harvestcli.core.nn.mask_head import decode_masks, gather_embeddings

IGNORE = 255


@dataclass(kw_only=True)
class SegLossConfig:
    det: LossConfig = field(default_factory=LossConfig)
    mask_weight: float = 1.0
    sem_weight: float = 2.0
    branch_only: bool = False  # v2's branch head: targets 2 -> 1, everything else labelled -> 0


def semantic_targets(semantic: torch.Tensor, *, branch_only: bool) -> torch.Tensor:
    """(B, H, W) int64 class targets for the semantic head (255 stays ignore)."""
    if not branch_only:
        return semantic
    out = (semantic == 2).long()
    return torch.where(semantic == IGNORE, torch.full_like(out, IGNORE), out)


def mask_loss(out, labels: dict[str, torch.Tensor], *, decoder: torch.nn.Module, anchors, strides) -> tuple[torch.Tensor, int]:
    """(sum over objects with masks of the mean pixel BCE, number of such objects)."""
    targets = labels["targets"]
    dev = out.det[0].device
    zero = torch.zeros((), device=dev)
    if not len(targets) or not out.mask_embed:
        return zero, 0
    n_a = len(anchors[0])
    grid_sizes = [(r.shape[2], r.shape[3]) for r in out.det]
    assigned = assign_targets(targets, anchors=anchors, strides=strides, grid_sizes=grid_sizes)
    valid = labels["mask_valid"].to(dev)
    zs, ts = [], []
    for lvl, asg in enumerate(assigned):
        keep = valid[asg.t]
        if not keep.any():
            continue
        zs.append(gather_embeddings(out.mask_embed, level=lvl, b=asg.b[keep], a=asg.a[keep], gy=asg.gy[keep],
                                    gx=asg.gx[keep], num_anchors=n_a))
        ts.append(asg.t[keep])
    if not zs:
        return zero, 0
    z = torch.cat(zs).float()
    t = torch.cat(ts)
    logits = decode_masks(decoder, z, mask_maps=tuple(getattr(out, "mask_maps", ())), image_index=targets[t, 0].long(),
                          boxes=targets[t, 2:6])  # the ground-truth box: the targets are relative to it
    target = labels["masks"].to(dev)[t].float()
    per_obj = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean((1, 2))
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
                config: SegLossConfig, detection: bool = True,
                segmentation: bool = True) -> tuple[torch.Tensor, dict[str, Any]]:
    """Total loss and its parts (box, obj, cls, mask, sem, n_pos, n_mask); `detection`/`segmentation` switch the
    task's terms off (schedule M2)."""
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
            s, n = mask_loss(out, labels, decoder=decoder, anchors=anchors, strides=strides)
            l_mask = s * config.mask_weight / bsz
            total = total + l_mask
            parts["mask"], parts["n_mask"] = float(l_mask.detach()), n
        l_sem = semantic_loss(out, labels, branch_only=config.branch_only) * config.sem_weight
        total = total + l_sem
        parts["sem"] = float(l_sem.detach())
    return total, parts
