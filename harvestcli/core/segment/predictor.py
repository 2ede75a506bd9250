"""Streaming instance + semantic segmentation with a DaSNet checkpoint, and the predictions file it writes.

    segmenter = Segmenter.load("dasnet.pt", config=PredictConfig(conf_thr=0.5))
    for seg in segmenter.stream(open_source("frames/").frames()):
        seg.boxes_xyxy, seg.scores, seg.masks (N, H, W) bool, seg.semantic (H, W) uint8 0/1/2

`Segmenter` is `core.predict.Detector` with DaSNet's forward and decoding: the same letterbox, batching,
prefetching and streaming. Decoding per image (`decode_outputs`):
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
the forward's thread; the stream also RLE-encodes the masks from their pasted regions (`FrameSegmentation.rles`,
what the writer stores).

`SegmentationWriter` extends `PredictionsWriter`: annotations carry COCO RLE `segmentation`, image entries a
`semantic_file` (relative to the predictions file's folder) written to DIR/semantic/NAME.png; resumable the
same way (part file; a frame whose PNG is missing is done again).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.names import FrameNames
from harvestcli.core.detect.predictor import (Detector, FrameDetections, PredictConfig, PredictionsWriter, _Done,
                                     detections_rows, image_record)
from harvestcli.core.records import CATEGORIES, Frame

SEMANTIC_DIR = "semantic"


@dataclass(frozen=True, eq=False)
class FrameSegmentation(FrameDetections):
    """Detections plus masks (N, H, W) bool in the frame's pixels and the semantic map (H, W) uint8."""

    masks: np.ndarray = None  # type: ignore[assignment]
    semantic: np.ndarray = None  # type: ignore[assignment]
    rles: list[dict[str, Any]] | None = None  # the masks' COCO RLEs when already encoded (else the writer does it)


def semantic_name(key: str, names: FrameNames | None = None) -> str:
    """DIR-relative path of a frame's semantic PNG: 'semantic/' + the key made file-safe (unique among `names`'
    frames, core/names.py) + '.png'."""
    return f"{SEMANTIC_DIR}/{(names or FrameNames()).stem(key)}.png"


# -- masks -> COCO RLE ------------------------------------------------------------------------------------------

def rles_from_masks(masks: np.ndarray, *, regions: Sequence[tuple[int, int, int, int] | None] | None = None,
                    ) -> list[dict[str, Any]]:
    """Full-image masks (N, H, W) -> COCO compressed RLEs, identical to `coco.rle_from_mask` of each mask, faster
    for masks that cover a few columns: the runs are found in the stripe of columns the mask touches, the empty
    columns either side are added as counts, and pycocotools compresses the counts. `regions`: per mask an
    (x0, y0, x1, y1) outside of which it is all False, or None for an empty mask (what `paste_masks_into` returns),
    so the stripe is found without reading the whole image."""
    from pycocotools import mask as mask_utils

    out = []
    n, h, w = masks.shape
    for i, m in enumerate(masks):
        if regions is None:
            cols = np.flatnonzero(m.any(0))
        elif regions[i] is None:
            cols = np.zeros(0, np.int64)
        else:
            rx0, ry0, rx1, ry1 = regions[i]
            cols = rx0 + np.flatnonzero(m[ry0:ry1, rx0:rx1].any(0))
        x0, x1 = (int(cols[0]), int(cols[-1]) + 1) if len(cols) else (0, 0)
        v = np.ascontiguousarray(m[:, x0:x1].T).ravel()  # the stripe's pixels, column-major
        if len(v):
            change = np.flatnonzero(v[1:] != v[:-1]) + 1
            counts = ([0] if v[0] else []) + np.diff(np.concatenate([[0], change, [len(v)]])).tolist()
        else:
            counts = [0]
        counts[0] += x0 * h
        tail = (w - x1) * h
        if tail:
            if len(counts) % 2:  # the last run is zeros
                counts[-1] += tail
            else:
                counts.append(tail)
        rle = mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)
        out.append({"size": [h, w], "counts": rle["counts"].decode("ascii")})
    return out


# -- decoding -----------------------------------------------------------------------------------------------------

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
    semantic: np.ndarray  # (H, W) uint8: v1 its classes, v2 the branch head's 0/1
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
        sem = semantic_from_logits(out.semantic[i], params=(k, px, py), size_hw=(h, w))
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
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list]:
    """The numpy part of `decode_outputs` for one image: masks pasted into their boxes, the semantic map composed;
    (boxes clipped float32, scores, labels, masks (N, H, W) bool, semantic (H, W) uint8, per mask the region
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
        sem = np.where(d.semantic == 1, np.uint8(2), np.uint8(0))
        for j, r in enumerate(regions):  # apple on the union of the masks, box region by box region
            if r is not None:
                x0, y0, x1, y1 = r
                np.copyto(sem[y0:y1, x0:x1], np.uint8(1), where=masks[j, y0:y1, x0:x1])
    else:
        sem = d.semantic
        masks = v1_instance_masks(sem, b)
        masks[~with_mask] = False
        regions = None
    bc = b.astype(np.float32)
    np.clip(bc, 0.0, np.array([w, h, w, h], np.float32), out=bc)
    return bc, sc, d.labels, masks, sem.astype(np.uint8), regions


def decode_outputs(out, *, model, model_config, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]],
                   conf_thr: float, iou_thr: float, max_det: int, masks_from: float | None = None,
                   ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Raw `DaSNetOutput` of a letterboxed batch -> per image (boxes (N, 4) xyxy image px, scores (N,), 0-based
    labels (N,), masks (N, H, W) bool, semantic (H, W) uint8). `masks_from`: masks only for scores at least this
    (the others get empty masks; validation keeps low-score boxes for AP without pasting their masks).
    `decode_network` (torch) then `decode_host` (numpy) per image."""
    net = decode_network(out, model=model, model_config=model_config, params=params, sizes_hw=sizes_hw,
                         conf_thr=conf_thr, iou_thr=iou_thr, max_det=max_det, masks_from=masks_from)
    return [decode_host(d, size_hw=hw)[:5] for d, hw in zip(net, sizes_hw)]


class Segmenter(Detector):
    """A loaded DaSNet: `detect(images)` for arrays (5-tuples per image), `stream(frames)` -> FrameSegmentation."""

    @classmethod
    def load(cls, weights: str | Path, *, config: PredictConfig | None = None) -> "Segmenter":
        from harvestcli.core.nn.checkpoint import load_checkpoint

        ckpt = load_checkpoint(weights)
        model = ckpt["model_config"].model
        if not model.startswith("dasnet"):
            raise InputError(weights, f"is a {model} detector checkpoint; harvest segment needs DaSNet weights "
                             "(harvest train --model dasnet-v2), or use harvest detect")
        return super().load(weights, config=config)

    def fold_batch_norms(self) -> int:
        """Fold the batch norms that follow convs into them (`nn.fuse`): a forward ~9% faster on this machine,
        the same outputs up to float rounding, so not bit-identical (on samples/orchard one semantic pixel of
        409,600 changed class): not done by default. In place on `self.model`, which is then for inference only
        (never on a model handed in from training). `parameter_count` keeps the checkpoint's parameter count for
        the summaries."""
        import torch

        from harvestcli.core.nn.modeling.fuse import fold_batch_norms

        self.parameter_count = sum(p.numel() for p in self.model.parameters())
        n = fold_batch_norms(self.model.eval())
        self.model = self.model.to(memory_format=torch.channels_last)
        return n

    def forward(self, batch_nhwc: np.ndarray):
        import torch

        from harvestcli.core.nn.modeling.dasnet import DaSNetOutput

        x = torch.from_numpy(batch_nhwc).permute(0, 3, 1, 2).to(self.device, non_blocking=True).float()
        with torch.inference_mode():
            if self.amp_dtype is not None:
                with torch.autocast(self.device.type, dtype=self.amp_dtype):
                    out = self.model(x)
            else:
                out = self.model(x)
        return DaSNetOutput(det=[r.float() for r in out.det], mask_embed=[e.float() for e in out.mask_embed],
                            semantic=out.semantic.float(), mask_maps=tuple(m.float() for m in out.mask_maps))

    def postprocess_network(self, raw, *, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]]) -> list:
        cfg = self.config
        return decode_network(raw, model=self.model, model_config=self.model_config, params=params,
                              sizes_hw=sizes_hw, conf_thr=cfg.conf_thr, iou_thr=cfg.iou_thr, max_det=cfg.max_det)

    def postprocess_host(self, net: list, *, sizes_hw: Sequence[tuple[int, int]]) -> list:
        out = []
        for d, hw in zip(net, sizes_hw):
            b, s, lab, m, sem, regions = decode_host(d, size_hw=hw)
            out.append((b, s, self.category_ids[lab], m, sem, regions))
        return out

    def postprocess(self, raw, *, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]]):
        net = self.postprocess_network(raw, params=params, sizes_hw=sizes_hw)
        return [det[:5] for det in self.postprocess_host(net, sizes_hw=sizes_hw)]

    def _result(self, frame: Frame, det: tuple) -> FrameSegmentation:
        b, s, c, m, sem = det[:5]
        rles = rles_from_masks(m, regions=det[5]) if len(det) > 5 else None  # as the writer stores them
        return FrameSegmentation(frame=frame, boxes_xyxy=b, scores=s, category_ids=c, masks=m, semantic=sem,
                                 rles=rles)


# -- the predictions file -----------------------------------------------------------------------------------------

def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    from harvestcli.core.atomic import write_bytes

    ok, buf = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover
        raise ValueError("OpenCV could not encode the semantic mask")
    write_bytes(path, buf.tobytes())


class SegmentationWriter(PredictionsWriter):
    """DIR/predictions.json with RLE masks and `semantic_file`s, DIR/semantic/*.png; resumable."""

    @staticmethod
    def _det_row(ann: Any) -> list[Any]:
        """[x, y, w, h, score, category_id, rle or None]: the detection row plus its mask."""
        return [*PredictionsWriter._det_row(ann), dict(ann.rle) if ann.rle is not None else None]

    def _semantic_names(self) -> FrameNames:
        """The frames' semantic PNG stems, those of an earlier run (resume) reserved first."""
        if getattr(self, "_names", None) is None:
            self._names = FrameNames()
            for rec in self.records:
                rel = rec.image.get("semantic_file")
                if isinstance(rel, str) and rel.startswith(f"{SEMANTIC_DIR}/") and rel.endswith(".png"):
                    self._names.reserve(rec.image["file_name"], rel[len(SEMANTIC_DIR) + 1:-4])
        return self._names

    def _semantic_ok(self, rec: _Done) -> bool:
        rel = rec.image.get("semantic_file")
        return isinstance(rel, str) and (self.out_dir / rel).is_file()

    def previous(self, frame: Frame) -> FrameSegmentation | None:
        from harvestcli.core.io.formats.coco import mask_from_rle

        if frame.key not in self.done:
            return None
        rec = self._by_key[frame.key]
        if not self._semantic_ok(rec):  # do the frame again
            self.done.discard(frame.key)
            self.records.remove(rec)
            del self._by_key[frame.key]
            return None
        import cv2

        rows = rec.dets
        d = np.asarray([r[:6] for r in rows], np.float64).reshape(-1, 6)
        boxes = np.concatenate([d[:, :2], d[:, :2] + d[:, 2:4]], 1).astype(np.float32)
        masks = np.zeros((len(rows), frame.height, frame.width), bool)
        for i, r in enumerate(rows):
            if len(r) > 6 and r[6] is not None:
                masks[i] = mask_from_rle(r[6])
        sem = cv2.imread(str(self.out_dir / rec.image["semantic_file"]), cv2.IMREAD_UNCHANGED)
        return FrameSegmentation(frame=frame, boxes_xyxy=boxes, scores=d[:, 4].astype(np.float32),
                                 category_ids=d[:, 5].astype(np.int64), masks=masks, semantic=sem)

    def add(self, det: FrameSegmentation) -> None:  # type: ignore[override]
        from harvestcli.core.io.formats.coco import rle_from_mask

        image = image_record(det.frame)
        rel = semantic_name(det.frame.key, self._semantic_names())
        _write_png(self.out_dir / rel, det.semantic)
        image["semantic_file"] = rel
        rles = det.rles if det.rles is not None else rles_from_masks(det.masks)
        rows = [row + [rle] for row, rle in zip(detections_rows(det), rles)]
        key = image["file_name"]
        if key in self._by_key:  # re-done on resume
            self.records.remove(self._by_key[key])
        self.done.add(key)
        self.records.append(_Done(image=image, dets=rows))
        self._by_key[key] = self.records[-1]
        self._fh.write(json.dumps({"image": image, "dets": rows}) + "\n")
        self._fh.flush()

    def dataset_dict(self, *, info: dict[str, Any] | None = None) -> dict[str, Any]:
        from harvestcli.core.io.formats.coco import rle_area, with_image_root

        images, annotations = [], []
        for i, rec in enumerate(self.records, 1):
            images.append({"id": i, **rec.image})
            for row in rec.dets:
                x, y, w, h, score, cat = row[:6]
                ann = {"id": len(annotations) + 1, "image_id": i, "category_id": int(cat), "bbox": [x, y, w, h],
                       "area": round(w * h, 4), "iscrowd": 0, "score": score}
                if len(row) > 6 and row[6] is not None:
                    ann["segmentation"] = row[6]
                    ann["area"] = rle_area(row[6])
                annotations.append(ann)
        data = {"info": {**(info or {}), "settings": self.settings}, "images": images, "annotations": annotations,
                "categories": [dict(c) for c in CATEGORIES]}
        return with_image_root(data, self.image_dir, self.path)  # file_name = the frame key, found from there


__all__ = ["FrameSegmentation", "Segmenter", "SegmentationWriter", "decode_outputs", "rles_from_masks", "semantic_name"]
