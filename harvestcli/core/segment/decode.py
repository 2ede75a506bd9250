"""DaSNet's raw outputs → boxes, instance masks and the semantic map, per image.

- boxes: the YOLO levels through `nn.postprocess` (score threshold, top-k, class-wise NMS), mapped back to the
  image's pixels;
- DaSNet-v2 masks: each kept box's embedding (its cell and anchor) through the shared decoder (a box-reading
  decoder also samples the box's input pixels and stride-8 map) -> an m x m mask -> pasted into the box (in image
  pixels, bilinear, threshold 0.5); the box scaled by the model's `mask_box_scale` about its centre, where that
  is above 1, so a mask may reach a little past its detected box;
- DaSNet-v1 masks: the semantic map's apple pixels inside each box, boxes taken by descending score (a pixel
  belongs to the first box that claims it);
- semantic map: the logits of the image's region of the letterboxed input, resized to the image (bilinear),
  argmax. v1: its classes directly (0 background, 1 apple, 2 branch). v2: 2 where the branch head says
  branch, then 1 on the union of the instance masks.

Decoding is split in `decode_network` (the torch part: boxes, NMS, the mask decoder on the kept boxes' gathered
embeddings, semantic argmax) and `decode_host` (numpy/OpenCV: each mask pasted into its in-box rectangle of a
column-major (N, H, W) array, the semantic map composed), so `PredictConfig(pipeline=True)` can run the first on
the forward's thread; `decode_outputs` runs both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def _gather_embeddings(mask_embed, *, image: int, flat_index, num_anchors: int):
    """The (n, D) embeddings of predictions `flat_index` (n,) of image `image`, indices into `nn.postprocess.decode`'s
    flat order (level, anchor, y, x), read from the per-level (B, A*D, H, W) maps (only those n cells are copied)."""
    import torch

    out = None
    start = 0
    for e in mask_embed:
        b, ch, h, w = e.shape
        d = ch // num_anchors
        size = num_anchors * h * w
        here = (flat_index >= start) & (flat_index < start + size)
        if out is None:
            out = torch.empty((len(flat_index), d), dtype=torch.float32, device=e.device)
        if bool(here.any()):
            r = flat_index[here] - start
            a, yx = r // (h * w), r % (h * w)
            out[here] = e.view(b, num_anchors, d, h, w)[image, a, :, yx // w, yx % w].float()
        start += size
    return out


def _select(boxes, scores, labels, *, conf_thr: float, iou_thr: float, max_det: int, pre_nms_topk: int = 1000):
    """Indices (into the flat predictions of one image) kept by threshold, top-k and class-wise NMS, best first."""
    import torch

    from harvestcli.core.nn.postprocess import batched_nms

    idx = torch.nonzero(scores >= conf_thr).flatten()
    if len(idx) > pre_nms_topk:
        idx = idx[torch.topk(scores[idx], pre_nms_topk).indices]
    keep = batched_nms(boxes[idx], scores[idx], labels[idx], iou_thr=iou_thr)[:max_det]
    return idx[keep]


def semantic_from_logits(logits, *, params: Sequence[float], size_hw: tuple[int, int]) -> np.ndarray:
    """(C, Hn, Wn) logits of a letterboxed input -> (H, W) uint8 argmax over the image's own region."""
    import torch
    import torch.nn.functional as F

    k, px, py = (float(v) for v in params)
    h, w = size_hw
    hn, wn = logits.shape[-2:]
    y0, x0 = int(round(py)), int(round(px))
    y1, x1 = min(hn, y0 + max(1, int(round(h * k)))), min(wn, x0 + max(1, int(round(w * k))))
    region = logits[None, :, y0:y1, x0:x1].float()
    with torch.inference_mode():
        full = region[0] if (y1 - y0, x1 - x0) == (h, w) else F.interpolate(
            region, size=(h, w), mode="bilinear", align_corners=False)[0]
        # argmax over classes by running comparisons (torch's argmax over the leading dim is ~20x slower here;
        # ties keep the lower class, as argmax); torch.where, not boolean-mask assignment (index_put is slow)
        if full.shape[0] == 2:
            label = (full[1] > full[0]).to(torch.uint8)
        else:
            best, label = full[0], torch.zeros((h, w), dtype=torch.uint8, device=full.device)
            for c in range(1, full.shape[0]):
                better = full[c] > best
                label = torch.where(better, torch.tensor(c, dtype=torch.uint8, device=full.device), label)
                best = torch.maximum(best, full[c])
    return label.cpu().numpy()


def v1_instance_masks(semantic: np.ndarray, boxes_xyxy: np.ndarray) -> np.ndarray:
    """DaSNet-v1: apple pixels of the semantic map inside each box (boxes best first; first claim wins)."""
    h, w = semantic.shape
    apple = semantic == 1
    free = apple.copy()
    out = np.zeros((len(boxes_xyxy), h, w), bool)
    for i, b in enumerate(np.asarray(boxes_xyxy, np.float64)):
        x0, y0 = int(np.clip(np.floor(b[0]), 0, w)), int(np.clip(np.floor(b[1]), 0, h))
        x1, y1 = int(np.clip(np.ceil(b[2]), 0, w)), int(np.clip(np.ceil(b[3]), 0, h))
        out[i, y0:y1, x0:x1] = free[y0:y1, x0:x1]
        free[y0:y1, x0:x1] = False
    return out


@dataclass(eq=False)
class _NetDecoded:
    """One image's decoding as far as torch goes (`decode_network`); `decode_host` makes the masks from it."""

    boxes: np.ndarray  # (N, 4) float64 xyxy image px, unclipped (the masks are relative to these boxes scaled
    # by the model's mask_box_scale: `mask_boxes`)
    scores: np.ndarray  # (N,) float32
    labels: np.ndarray  # (N,) int64, 0-based
    semantic: np.ndarray | None  # (H, W) uint8: v1 its classes, v2 the branch head's 0/1; None: not computed
    with_mask: np.ndarray  # (N,) bool: the boxes that get a mask
    probs: np.ndarray | None  # v2: (with_mask.sum(), m, m) float32 mask probabilities
    v2: bool
    mask_boxes: np.ndarray | None = None  # v2: (with_mask.sum(), 4) float64 image px, the boxes `probs` cover


def decode_network(out, *, model, model_config, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]],
                   conf_thr: float, iou_thr: float, max_det: int, masks_from: float | None = None) -> list[_NetDecoded]:
    """The torch part of `decode_outputs`: boxes, NMS, the mask decoder network on the kept boxes, semantic
    argmax; per image."""
    import torch

    from harvestcli.core.nn.modeling.mask_head import decode_masks, mask_boxes
    from harvestcli.core.nn.postprocess import decode

    v2 = model_config.model == "dasnet-v2"
    n_a = len(model_config.anchors[0])
    with torch.inference_mode():
        det = [r.float() for r in out.det]
        boxes, scores, labels = decode(det, anchors=model_config.anchors, strides=model_config.strides)
        maps = tuple(getattr(out, "mask_maps", ()))
    results = []
    for i, ((k, px, py), (h, w)) in enumerate(zip(params, sizes_hw)):
        keep = _select(boxes[i], scores[i], labels[i], conf_thr=conf_thr, iou_thr=iou_thr, max_det=max_det)
        b = boxes[i][keep].cpu().numpy().astype(np.float64)
        b = (b - np.array([px, py, px, py])) / float(k)  # unclipped: the mask is relative to this box (scaled)
        sc = scores[i][keep].cpu().numpy().astype(np.float32)
        lab = labels[i][keep].cpu().numpy().astype(np.int64)
        sem = None if out.semantic is None else semantic_from_logits(out.semantic[i], params=(k, px, py),
                                                                    size_hw=(h, w))
        with_mask = np.ones(len(sc), bool) if masks_from is None else sc >= masks_from
        probs = mb = None
        if v2 and with_mask.any():
            sel = keep[torch.as_tensor(with_mask)]
            with torch.inference_mode():  # the box in input pixels, as in training
                z = _gather_embeddings(out.mask_embed, image=i, flat_index=sel, num_anchors=n_a)
                net_boxes = mask_boxes(boxes[i][sel], scale=model.mask_decoder.box_scale)
                logits = decode_masks(model.mask_decoder, z, mask_maps=maps,
                                      image_index=torch.full((len(sel),), i, dtype=torch.long), boxes=net_boxes)
                probs = logits.sigmoid().cpu().numpy()
            if model.mask_decoder.box_scale != 1.0:
                mb = (net_boxes.cpu().numpy().astype(np.float64) - np.array([px, py, px, py])) / float(k)
        results.append(_NetDecoded(boxes=b, scores=sc, labels=lab, semantic=sem, with_mask=with_mask, probs=probs,
                                   v2=v2, mask_boxes=mb))
    return results


def decode_host(d: _NetDecoded, *, size_hw: tuple[int, int],
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, list]:
    """The numpy part of `decode_outputs` for one image: masks pasted into their boxes, the semantic map composed;
    (boxes clipped float32, scores, labels, masks (N, H, W) bool, semantic (H, W) uint8 or None where the
    network ran without its branch head (`DaSNetV2.instances`), per mask the region
    outside of which it is False, or None)."""
    from harvestcli.core.nn.modeling.mask_head import empty_masks, paste_masks_into

    h, w = size_hw
    b, sc, with_mask = d.boxes, d.scores, d.with_mask
    regions: list = [None] * len(sc)
    if d.v2:
        masks = empty_masks(len(sc), height=h, width=w)
        rows = np.flatnonzero(with_mask)
        if len(rows):
            pasted = b[rows] if d.mask_boxes is None else d.mask_boxes
            for j, r in zip(rows.tolist(), paste_masks_into(masks, d.probs, pasted, rows=rows.tolist())):
                regions[j] = r
        sem: np.ndarray | None = None
        if d.semantic is not None:
            sem = np.where(d.semantic == 1, np.uint8(2), np.uint8(0))
            for j, r in enumerate(regions):  # apple on the union of the masks, box region by box region
                if r is not None:
                    x0, y0, x1, y1 = r
                    np.copyto(sem[y0:y1, x0:x1], np.uint8(1), where=masks[j, y0:y1, x0:x1])
    else:
        if d.semantic is None:
            raise ValueError("decode_host: DaSNet-v1's masks need its semantic map")
        sem = d.semantic
        masks = v1_instance_masks(sem, b)
        masks[~with_mask] = False
        regions = None
    bc = b.astype(np.float32)
    np.clip(bc, 0.0, np.array([w, h, w, h], np.float32), out=bc)
    return bc, sc, d.labels, masks, None if sem is None else sem.astype(np.uint8), regions


def decode_outputs(out, *, model, model_config, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]],
                   conf_thr: float, iou_thr: float, max_det: int, masks_from: float | None = None,
                   ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]]:
    """Raw `DaSNetOutput` of a letterboxed batch -> per image (boxes (N, 4) xyxy image px, scores (N,), 0-based
    labels (N,), masks (N, H, W) bool, semantic (H, W) uint8, None for `DaSNetV2.instances`'s outputs). `masks_from`: masks only for scores at least this
    (the others get empty masks; validation keeps low-score boxes for AP without pasting their masks).
    `decode_network` (torch) then `decode_host` (numpy) per image."""
    net = decode_network(out, model=model, model_config=model_config, params=params, sizes_hw=sizes_hw,
                         conf_thr=conf_thr, iou_thr=iou_thr, max_det=max_det, masks_from=masks_from)
    return [decode_host(d, size_hw=hw)[:5] for d, hw in zip(net, sizes_hw)]


__all__ = ["decode_host", "decode_network", "decode_outputs", "semantic_from_logits", "v1_instance_masks"]
