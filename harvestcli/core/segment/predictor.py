"""Streaming instance + semantic segmentation with a DaSNet checkpoint.

    segmenter = Segmenter.load("dasnet.pt", config=PredictConfig(conf_thr=0.5))
    for seg in segmenter.stream(open_source("frames/").frames()):
        seg.boxes_xyxy, seg.scores, seg.masks (N, H, W) bool, seg.semantic (H, W) uint8 0/1/2

`Segmenter` is `core.detect.predictor.Detector` with DaSNet's forward and decoding (`segment.decode`): the same
letterbox, batching, prefetching and streaming. The stream also RLE-encodes the masks from their pasted regions
(`FrameSegmentation.rles`, what `segment.writer.SegmentationWriter` stores).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.detect.predictor import Detections, Detector, FrameDetections, PredictConfig
from harvestcli.core.errors import InputError, ModelError
from harvestcli.core.records import Frame
from harvestcli.core.segment.decode import decode_host, decode_network
from harvestcli.core.segment.rle import rles_from_masks


def _check_masks(n: int, masks: Any, semantic: Any) -> None:
    """ModelError unless masks are (n, H, W) bool and the semantic map (H, W) uint8 (each may be None)."""
    problems = []
    if masks is not None and not (isinstance(masks, np.ndarray) and masks.dtype == np.bool_ and masks.ndim == 3
                                  and masks.shape[0] == n):
        problems.append(f"masks {_described(masks)}, expected ({n}, H, W) bool")
    if semantic is not None and not (isinstance(semantic, np.ndarray) and semantic.dtype == np.uint8
                                     and semantic.ndim == 2):
        problems.append(f"semantic {_described(semantic)}, expected (H, W) uint8")
    elif not problems and masks is not None and semantic is not None and masks.shape[1:] != semantic.shape:
        problems.append(f"masks {_described(masks)} and semantic {_described(semantic)} differ in size")
    if problems:
        raise ModelError("segmentation that does not fit together: " + "; ".join(problems))


def _described(a: Any) -> str:
    return f"{tuple(a.shape)} {a.dtype}" if isinstance(a, np.ndarray) else type(a).__name__


@dataclass(frozen=True, eq=False)
class Segmentation(Detections):
    """One image's detections plus masks (N, H, W) bool in its pixels and the semantic map (H, W) uint8 (0
    background, 1 apple, 2 branch); what `Segmenter.detect` returns. Unpacks as (boxes, scores, category_ids,
    masks, semantic)."""

    masks: np.ndarray
    semantic: np.ndarray

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_masks(len(self), self.masks, self.semantic)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.boxes_xyxy, self.scores, self.category_ids, self.masks, self.semantic))


@dataclass(frozen=True, eq=False)
class FrameSegmentation(FrameDetections):
    """Detections plus masks (N, H, W) bool in the frame's pixels and the semantic map (H, W) uint8."""

    masks: np.ndarray = None  # type: ignore[assignment]
    semantic: np.ndarray = None  # type: ignore[assignment]
    rles: list[dict[str, Any]] | None = None  # the masks' COCO RLEs when already encoded (else the writer does it)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_masks(len(self), self.masks, self.semantic)


class Segmenter(Detector):
    """A loaded DaSNet: `detect(images)` -> Segmentation per image, `stream(frames)` -> FrameSegmentation."""

    @classmethod
    def load(cls, weights: str | Path, *, config: PredictConfig | None = None) -> Segmenter:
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
        from harvestcli.core.nn.modeling.dasnet import DaSNetOutput

        out = self._model_outputs(batch_nhwc)
        return DaSNetOutput(det=[r.float() for r in out.det], mask_embed=[e.float() for e in out.mask_embed],
                            semantic=out.semantic.float(), mask_maps=tuple(m.float() for m in out.mask_maps))

    def forward_instances(self, batch_nhwc: np.ndarray):
        """`forward` without the semantic map where the model can leave it out (DaSNet-v2: `instances`, no
        branch head; v1's masks come from its semantic map, so it runs whole); postprocessing then gives a
        semantic of None."""
        from harvestcli.core.nn.modeling.dasnet import DaSNetOutput

        if not hasattr(self.model, "instances"):
            return self.forward(batch_nhwc)
        out = self._model_outputs(batch_nhwc, part="instances")
        return DaSNetOutput(det=[r.float() for r in out.det], mask_embed=[e.float() for e in out.mask_embed],
                            semantic=None, mask_maps=tuple(m.float() for m in out.mask_maps))

    def postprocess_network(self, raw, *, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]],
                            masks_from: float | None = None) -> list:
        cfg = self.config
        return decode_network(raw, model=self.model, model_config=self.model_config, params=params,
                              sizes_hw=sizes_hw, conf_thr=cfg.conf_thr, iou_thr=cfg.iou_thr, max_det=cfg.max_det,
                              masks_from=masks_from)

    def postprocess_host(self, net: list, *, sizes_hw: Sequence[tuple[int, int]]) -> list:
        out = []
        for d, hw in zip(net, sizes_hw):
            b, s, lab, m, sem, regions = decode_host(d, size_hw=hw)
            out.append((b, s, self.category_ids[lab], m, sem, regions))
        return out

    def postprocess(self, raw, *, params: np.ndarray, sizes_hw: Sequence[tuple[int, int]],
                    masks_from: float | None = None):
        """Per image (boxes, scores, category ids, masks, semantic). `masks_from`: masks only for scores at least
        this (the others' masks are empty)."""
        net = self.postprocess_network(raw, params=params, sizes_hw=sizes_hw, masks_from=masks_from)
        return [det[:5] for det in self.postprocess_host(net, sizes_hw=sizes_hw)]

    def _detections(self, det: tuple) -> Segmentation:
        return Segmentation(*det[:5])

    def _result(self, frame: Frame, det: tuple) -> FrameSegmentation:
        b, s, c, m, sem = det[:5]
        rles = rles_from_masks(m, regions=det[5]) if len(det) > 5 else None  # as the writer stores them
        return FrameSegmentation(frame=frame, boxes_xyxy=b, scores=s, category_ids=c, masks=m, semantic=sem,
                                 rles=rles)


__all__ = ["FrameSegmentation", "Segmentation", "Segmenter"]
