"""`harvest label --method model`: apple boxes and instance masks from a harvest network (SPEC §4 "label").

    labeller = ModelLabeller.load(None)            # the bundled DaSNet-v2 (boxes + masks)
    labeller = ModelLabeller.load("runs/labels")   # a folder from `label --fit` (labeller.pt + labeller.json)
    labeller = ModelLabeller.load("lednet.pt")     # any harvest checkpoint (LedNet: boxes only)
    for frame, result in labeller.stream(frames):
        result.labels  (score >= threshold, best first), result.review  (review.ImageReview)

Each frame runs twice through the network: as it is (boxes, masks, the segmenter's own `core.segment` decoding)
and mirrored left-right at 3/4 of the size (boxes only), a cheap test-time check whose disagreement with the first view feeds the
review list (review.py). Candidates down to `threshold - margin` are decoded too, so the review sees the labels
that sit just under the threshold; only those at or above it are labels.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.label.review import ImageReview, review_image
from harvestcli.core.records import Frame

WEIGHTS_NAME = "labeller.pt"
SIDECAR_NAME = "labeller.pt.json"
DEFAULT_THRESHOLD = 0.5
REVIEW_MARGIN = 0.15  # scores within this of the threshold count as "near" (and are decoded, for the review)
STAGES = ("pre", "forward", "post", "flip")
# The review's second view is mirrored AND smaller: a label that holds under one change of orientation and one of
# scale is a safer one, and at 3/4 of the side the view costs ~0.56 of a forward (the labeller's time budget).
REVIEW_VIEW_SCALE = 0.75


@dataclass(frozen=True, kw_only=True)
class ModelLabel:
    box_xyxy: tuple[float, float, float, float]
    score: float
    rle: dict[str, Any] | None  # COCO RLE of the instance mask (None: a boxes-only model)


@dataclass(frozen=True)
class ModelResult:
    labels: list[ModelLabel]
    review: ImageReview


@dataclass
class StageTimes:
    seconds: dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in STAGES})
    images: int = 0


def default_weights() -> Path:
    from harvestcli.core.nn.checkpoint import bundled_weights

    return bundled_weights("dasnet_v2_lwnet.pt")


def resolve_model_path(path: str | Path | None) -> tuple[Path, dict[str, Any] | None]:
    """(weights file, its labeller sidecar or None) for --model: None (the bundled segmenter), a folder holding
    labeller.pt, a labeller.pt, or any harvest checkpoint."""
    if path is None:
        weights = default_weights()
        if not weights.is_file():
            raise InputError(weights, "the bundled segmenter is not installed; pass --model CHECKPOINT")
    else:
        p = Path(path)
        weights = p / WEIGHTS_NAME if p.is_dir() else p
        if p.is_dir() and not weights.is_file():
            raise InputError(p, f"holds no {WEIGHTS_NAME} (a folder from `harvest label --fit` has one)")
    sidecar_path = weights.parent / SIDECAR_NAME if weights.name == WEIGHTS_NAME else None
    sidecar = None
    if sidecar_path is not None and sidecar_path.is_file():
        try:
            sidecar = json.loads(sidecar_path.read_text())
        except ValueError as err:
            raise InputError(sidecar_path, f"is not valid JSON ({err})") from None
        if not isinstance(sidecar, dict) or not isinstance(sidecar.get("threshold"), (int, float)):
            raise InputError(sidecar_path, "has no numeric 'threshold' (not a labeller sidecar)")
    return weights, sidecar


def check_model(path: str | Path | None) -> None:
    """InputError naming the file when --model `path` is not a harvest checkpoint or labeller folder (read with
    torch's weights-only loader: a pickle that would run code is refused unread)."""
    from harvestcli.core.nn.checkpoint import load_checkpoint

    load_checkpoint(resolve_model_path(path)[0])


class ModelLabeller:
    """A harvest network as a labeller: `label(image)` for an array, `stream(frames)` for a source's frames."""

    def __init__(self, detector, *, threshold: float, weights: Path, sidecar: dict[str, Any] | None = None,
                 margin: float = REVIEW_MARGIN) -> None:
        self.detector = detector
        self.threshold = float(threshold)
        self.weights = weights
        self.sidecar = sidecar
        self.margin = margin
        self.masks = detector.model_config.model.startswith("dasnet")
        self.times = StageTimes()

    @classmethod
    def load(cls, path: str | Path | None = None, *, threshold: float | None = None, imgsz: int | None = None,
             device: str = "cpu", margin: float = REVIEW_MARGIN) -> ModelLabeller:
        """The labeller at `path` (see resolve_model_path); `threshold` None: the sidecar's, else 0.5. Not a
        harvest checkpoint (or a pickle that would run code): InputError naming the file."""
        from harvestcli.core.detect.predictor import Detector, PredictConfig
        from harvestcli.core.nn.checkpoint import load_checkpoint

        weights, sidecar = resolve_model_path(path)
        ckpt = load_checkpoint(weights)  # refuses what is not ours before anything is built
        if threshold is None:
            threshold = float(sidecar["threshold"]) if sidecar else DEFAULT_THRESHOLD
        if imgsz is None and sidecar and sidecar.get("imgsz"):
            imgsz = int(sidecar["imgsz"])
        config = PredictConfig(conf_thr=max(0.01, float(threshold) - margin), imgsz=imgsz, batch=1, device=device,
                               prefetch=False)
        if ckpt["model_config"].model.startswith("dasnet"):
            from harvestcli.core.segment.predictor import Segmenter

            detector = Segmenter.load(weights, config=config)
        else:
            detector = Detector.load(weights, config=config)
        return cls(detector, threshold=float(threshold), weights=weights, sidecar=sidecar, margin=margin)

    def _flipped_boxes(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (in the unflipped image's pixels) and scores of the image mirrored left-right and shrunk to
        REVIEW_VIEW_SCALE of the network size."""
        from harvestcli.core.detect.predictor import Detector
        from harvestcli.core.nn.data.detection import inference_shape, letterbox

        det = self.detector
        flipped = np.ascontiguousarray(image[:, ::-1])
        size = max(32, int(round(det.imgsz * REVIEW_VIEW_SCALE / 32)) * 32)
        lb, k, (px, py) = letterbox(flipped, size_hw=inference_shape(*image.shape[:2], imgsz=size))
        batch, params = lb[None], np.array([(k, px, py)], np.float32)
        raw = Detector.forward(det, batch)  # the detection path alone, also for a segmenter
        boxes, scores, _ = Detector.postprocess(det, raw, params=params, sizes_hw=[image.shape[:2]])[0]
        w = image.shape[1]
        boxes = boxes.astype(np.float64).reshape(-1, 4)
        boxes = np.stack([w - boxes[:, 2], boxes[:, 1], w - boxes[:, 0], boxes[:, 3]], 1)
        return boxes, scores.astype(np.float64)

    def label(self, image: np.ndarray) -> ModelResult:
        """Labels and review signals of one (H, W, 3) uint8 RGB image."""
        from harvestcli.core.segment.rle import rles_from_masks

        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(None, f"the labeller needs an HxWx3 uint8 RGB image, got {image.shape} {image.dtype}")
        det, t = self.detector, self.times.seconds
        t0 = time.perf_counter()
        batch, params = det.preprocess([image])
        t1 = time.perf_counter()
        # a segmenter: no branch head (labels are apples) and masks only for the labels, not the near-misses
        raw = det.forward_instances(batch) if self.masks else det.forward(batch)
        t2 = time.perf_counter()
        sizes = [image.shape[:2]]
        out = (det.postprocess(raw, params=params, sizes_hw=sizes, masks_from=self.threshold) if self.masks
               else det.postprocess(raw, params=params, sizes_hw=sizes))[0]
        boxes, scores = np.asarray(out[0], np.float64).reshape(-1, 4), np.asarray(out[1], np.float64)
        keep = scores >= self.threshold
        rles = fills = None
        if self.masks:
            masks = out[3][keep]
            rles = rles_from_masks(masks) if len(masks) else []
            areas = np.maximum((boxes[keep, 2] - boxes[keep, 0]) * (boxes[keep, 3] - boxes[keep, 1]), 1.0)
            fills = masks.reshape(len(masks), -1).sum(1) / areas if len(masks) else np.zeros(0)
        t3 = time.perf_counter()
        fboxes, fscores = self._flipped_boxes(image)
        t4 = time.perf_counter()
        t["pre"] += t1 - t0
        t["forward"] += t2 - t1
        t["post"] += t3 - t2
        t["flip"] += t4 - t3
        self.times.images += 1
        labels = [ModelLabel(box_xyxy=tuple(float(v) for v in boxes[i]), score=float(scores[i]),
                             rle=rles[j] if rles is not None else None) for j, i in enumerate(np.flatnonzero(keep))]
        review = review_image(boxes=boxes, scores=scores, threshold=self.threshold, margin=self.margin,
                              flip_boxes=fboxes, flip_scores=fscores, fills=fills)
        return ModelResult(labels=labels, review=review)

    def stream(self, frames: Iterable[Frame]) -> Iterator[tuple[Frame, ModelResult]]:
        for frame in frames:
            yield frame, self.label(frame.color)

    def info(self) -> dict[str, Any]:
        cfg = self.detector.model_config
        return {"weights": str(self.weights), "model": cfg.model, "backbone": cfg.backbone, "masks": self.masks,
                "imgsz": self.detector.imgsz, "threshold": self.threshold,
                "fitted": bool(self.sidecar)}


__all__ = ["check_model", "ModelLabel", "ModelLabeller", "ModelResult", "SIDECAR_NAME", "WEIGHTS_NAME", "default_weights",
           "resolve_model_path"]
