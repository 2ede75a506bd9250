"""Batched inference on images: letterbox -> model -> decode + NMS -> boxes in image pixels."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from harvestcli.core.nn.data.detection import EvalDataset, Sample, eval_collate, letterbox
from harvestcli.core.nn.modeling.model import ModelConfig
from harvestcli.core.nn.postprocess import postprocess
from harvestcli.core.records import Annotation, Dataset

Detections = tuple[np.ndarray, np.ndarray, np.ndarray]  # boxes xyxy (N, 4) image px, scores (N,), labels (N,)


@torch.no_grad()
def predict_batch(model: torch.nn.Module, images: torch.Tensor, *, config: ModelConfig, conf_thr: float = 0.5,
                  iou_thr: float = 0.45, max_det: int = 300, amp: str | None = None) -> list[tuple[torch.Tensor, ...]]:
    """Raw (B, 3, H, W) uint8/float 0..255 RGB network inputs -> per image (boxes xyxy input px, scores,
    labels) on the CPU."""
    dev = next(model.parameters()).device
    x = images.to(dev, non_blocking=True).float().contiguous(memory_format=torch.channels_last)
    if amp == "bf16":
        with torch.autocast(dev.type, dtype=torch.bfloat16):
            raw = model(x)
    else:
        raw = model(x)
    raw = getattr(raw, "det", raw)  # a DaSNet's outputs: its detection levels
    out = postprocess([r.float() for r in raw], anchors=config.anchors, strides=config.strides, conf_thr=conf_thr,
                      iou_thr=iou_thr, max_det=max_det)
    return [tuple(t.cpu() for t in o) for o in out]


def predict_image(model: torch.nn.Module, image: np.ndarray, *, config: ModelConfig, imgsz: int,
                  conf_thr: float = 0.5, iou_thr: float = 0.45, max_det: int = 300) -> Detections:
    """One (H, W, 3) uint8 RGB image -> detections in its pixels (square letterbox to imgsz)."""
    lb, k, (px, py) = letterbox(image, size_hw=(imgsz, imgsz))
    x = torch.from_numpy(np.ascontiguousarray(lb.transpose(2, 0, 1)))[None]
    (b, s, l), = predict_batch(model, x, config=config, conf_thr=conf_thr, iou_thr=iou_thr, max_det=max_det)
    return _unletterbox(b.numpy(), k, px, py, image.shape[:2]), s.numpy(), l.numpy()


def _unletterbox(boxes: np.ndarray, k: float, px: float, py: float, hw: tuple[int, int]) -> np.ndarray:
    b = (boxes - np.array([px, py, px, py], np.float32)) / k
    b[:, 0::2] = b[:, 0::2].clip(0, hw[1])
    b[:, 1::2] = b[:, 1::2].clip(0, hw[0])
    return b


def predict_samples(model: torch.nn.Module, samples: Sequence[Sample], *, config: ModelConfig, imgsz: int,
                    batch: int = 8, conf_thr: float = 0.001, iou_thr: float = 0.45, max_det: int = 300,
                    workers: int = 0, amp: str | None = None,
                    on_batch: Callable[[int, int], None] | None = None) -> list[Detections]:
    """Detections for every sample, in sample order, in image pixels."""
    ds = EvalDataset(list(samples), imgsz=imgsz)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=False, num_workers=workers,
                                         collate_fn=eval_collate)
    out: list[Detections] = [None] * len(ds)  # type: ignore[list-item]
    was_training = model.training
    model.eval()
    try:
        for bi, (imgs, idx, ks, pxs, pys) in enumerate(loader):
            dets = predict_batch(model, imgs, config=config, conf_thr=conf_thr, iou_thr=iou_thr, max_det=max_det,
                                 amp=amp)
            for (b, s, l), i, k, px, py in zip(dets, idx, ks, pxs, pys):
                smp = samples[i]
                out[i] = (_unletterbox(b.numpy(), k, px, py, (smp.height, smp.width)), s.numpy(), l.numpy())
            if on_batch is not None:
                on_batch(bi + 1, len(loader))
    finally:
        model.train(was_training)
    return out


def predictions_dataset(gt: Dataset, samples: Sequence[Sample], dets: Sequence[Detections], *,
                        category_ids: Sequence[int]) -> Dataset:
    """A predictions Dataset (GT's images and ids; boxes [x, y, w, h] with scores)."""
    anns = []
    for smp, (b, s, l) in zip(samples, dets):
        for box, score, lab in zip(b, s, l):
            x1, y1, x2, y2 = (float(v) for v in box)
            anns.append(Annotation(id=len(anns) + 1, image_id=smp.image_id, category_id=int(category_ids[int(lab)]),
                                   bbox_xywh=(x1, y1, max(x2 - x1, 0.0), max(y2 - y1, 0.0)), score=float(score)))
    return Dataset(images=list(gt.images), annotations=anns, categories=list(gt.categories), root=gt.root)
