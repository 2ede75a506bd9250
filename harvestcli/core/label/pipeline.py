"""One image → apple labels: pixel classes per level → patches + circle Hough → NCC refinement → ROI head."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from harvestcli.core.errors import InputError

from .centres import Candidate, find_candidates, nms
from .features import pyramid_features
from .model import FILTER_NAME, LabellerModel
from .refine import refine_box

STAGES = ("features", "pixels", "centres", "refine", "filter")


@dataclass(frozen=True, kw_only=True)
class Label:
    box_xyxy: tuple[float, float, float, float]
    score: float  # the NCC value of the refinement
    fruit_prob: float | None  # the ROI head's fruit probability (None with the filter off)
    level: int  # pyramid level the centre came from (0 = 1/4)


@dataclass
class StageTimes:
    seconds: dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in STAGES})
    images: int = 0

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] += dt


class Labeller:
    """Runs a LabellerModel. `use_filter=False` skips the CNN (and never imports torch)."""

    def __init__(self, model: LabellerModel, *, use_filter: bool = True, threads: int = 1) -> None:
        self.model = model
        self.use_filter = use_filter and model.has_filter
        self._filter = None
        self.threads = threads
        self.times = StageTimes()

    @property
    def roi_filter(self):
        if self._filter is None:
            from .roi_filter import RoiFilter

            if self.model.filter_state is not None:
                self._filter = RoiFilter(self.model.filter_state, threads=self.threads)
            else:
                assert self.model.path is not None
                self._filter = RoiFilter.load(self.model.path.parent / FILTER_NAME, threads=self.threads)
        return self._filter

    def foreground_maps(self, image_rgb: np.ndarray) -> list[np.ndarray]:
        t0 = time.perf_counter()
        feats = pyramid_features(image_rgb, window_px=self.model.params.window_px, scales=self.model.params.scales)
        t1 = time.perf_counter()
        maps = [self.model.pixels.apple_map(f) for f in feats]
        t2 = time.perf_counter()
        self.times.add("features", t1 - t0)
        self.times.add("pixels", t2 - t1)
        return maps

    def candidates(self, image_rgb: np.ndarray, fg_maps: list[np.ndarray]) -> list[Candidate]:
        t0 = time.perf_counter()
        p = self.model.params
        cands = find_candidates(fg_maps, scales=p.scales, patch_area_px=p.patch_area_px,
                                image_size_wh=(image_rgb.shape[1], image_rgb.shape[0]), merge_iou=p.merge_iou)
        self.times.add("centres", time.perf_counter() - t0)
        return cands

    def label(self, image_rgb: np.ndarray, *, min_score: float | None = None) -> list[Label]:
        """Labels of one (H, W, 3) uint8 RGB image, best score first; `min_score` defaults to the model's."""
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
            raise InputError(None, f"the labeller needs an HxWx3 uint8 RGB image, got {image_rgb.shape} {image_rgb.dtype}")
        threshold = self.model.score_threshold if min_score is None else min_score
        fg_maps = self.foreground_maps(image_rgb)
        cands = self.candidates(image_rgb, fg_maps)
        labels = self.refine(image_rgb, fg_maps, cands)
        self.times.images += 1
        return [lab for lab in labels if lab.score >= threshold]

    def refine(self, image_rgb: np.ndarray, fg_maps: list[np.ndarray], cands: list[Candidate]) -> list[Label]:
        """NCC refinement of every candidate (its value is the score), then the ROI head (when used) drops the
        non-fruit ROIs and regresses the others' boxes; a final NMS by score."""
        p = self.model.params
        H, W = image_rgb.shape[:2]
        t0 = time.perf_counter()
        fine = fg_maps[0]
        refined, scores = [], []
        for c in cands:
            rb, score = refine_box(fine, c.box_xyxy, self.model.template, map_scale=p.scales[0])
            refined.append(rb)
            scores.append(score)
        boxes = np.array(refined, np.float64).reshape(-1, 4)
        score_arr = np.array(scores, np.float64)
        levels = np.array([c.level for c in cands], np.int64)
        t1 = time.perf_counter()
        probs: np.ndarray | None = None
        if self.use_filter and len(boxes):
            probs, boxes = self.roi_filter.predict(image_rgb, boxes)
            keep = probs >= p.filter_min_prob
            boxes, probs, score_arr, levels = boxes[keep], probs[keep], score_arr[keep], levels[keep]
        t2 = time.perf_counter()
        out: list[Label] = []
        if len(boxes):
            boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0.0, float(W))
            boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0.0, float(H))
            valid = (boxes[:, 2] - boxes[:, 0] > 1) & (boxes[:, 3] - boxes[:, 1] > 1)
            idx = np.flatnonzero(valid)
            keep = idx[nms(boxes[idx], score_arr[idx], iou=p.final_iou)] if len(idx) else idx
            for i in keep:
                out.append(Label(box_xyxy=tuple(float(v) for v in boxes[i]), score=float(score_arr[i]),
                                 fruit_prob=None if probs is None else float(probs[i]), level=int(levels[i])))
        self.times.add("refine", t1 - t0)
        self.times.add("filter", t2 - t1)
        return out
