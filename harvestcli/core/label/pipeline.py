"""One image → apple labels: pixel classes per level → patches + circle Hough → NCC refinement → ROI head."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.label.centres import Candidate, find_candidates, nms
from harvestcli.core.label.features import pyramid_features
from harvestcli.core.label.model import FILTER_NAME, LabellerModel
from harvestcli.core.label.refine import ncc_at, refine_box

STAGES = ("features", "pixels", "centres", "refine", "filter")


@dataclass(frozen=True, kw_only=True)
class Label:
    box_xyxy: tuple[float, float, float, float]
    score: float  # the NCC value at the label's box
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
            from harvestcli.core.label.roi_filter import RoiFilter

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
        """NCC refinement of every candidate, then the ROI head (when used) regresses the boxes and drops the
        non-fruit ROIs; a final NMS by score. The score is the NCC value of the label's box (after the head's
        regression, the template laid over the moved box)."""
        rois = self.rois(image_rgb, fg_maps, cands)
        t0 = time.perf_counter()
        out = self.finish(rois, image_size_wh=(image_rgb.shape[1], image_rgb.shape[0]))
        self.times.add("refine", time.perf_counter() - t0)
        return out

    def rois(self, image_rgb: np.ndarray, fg_maps: list[np.ndarray], cands: list[Candidate]) -> Rois:
        """Every candidate NCC-refined and, with the head, regressed and scored (nothing dropped yet)."""
        p = self.model.params
        t0 = time.perf_counter()
        refined, scores = [], []
        for c in cands:
            rb, score = refine_box(fg_maps[0], c.box_xyxy, self.model.template, map_scale=p.scales[0])
            refined.append(rb)
            scores.append(score)
        boxes = np.array(refined, np.float64).reshape(-1, 4)
        rois = Rois(boxes=boxes, scores=np.array(scores, np.float64),
                    levels=np.array([c.level for c in cands], np.int64), probs=None)
        t1 = time.perf_counter()
        self.times.add("refine", t1 - t0)
        if self.use_filter and len(boxes):
            rois.probs, rois.boxes = self.roi_filter.predict(image_rgb, boxes)
            # the score describes the label's box: the NCC value of the template laid over the regressed box
            rois.scores = np.array([ncc_at(fg_maps[0], tuple(b), self.model.template, map_scale=p.scales[0])
                                    for b in rois.boxes], np.float64)
            self.times.add("filter", time.perf_counter() - t1)
        return rois

    def finish(self, rois: Rois, *, image_size_wh: tuple[int, int],
               filter_min_prob: float | None = None) -> list[Label]:
        """The labels of `rois`: head probability >= the threshold, boxes clipped to the image, NMS by score."""
        p = self.model.params
        W, H = image_size_wh
        boxes, scores, levels, probs = rois.boxes.copy(), rois.scores, rois.levels, rois.probs
        if probs is not None:
            keep = probs >= (p.filter_min_prob if filter_min_prob is None else filter_min_prob)
            boxes, scores, levels, probs = boxes[keep], scores[keep], levels[keep], probs[keep]
        out: list[Label] = []
        if len(boxes):
            boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0.0, float(W))
            boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0.0, float(H))
            valid = (boxes[:, 2] - boxes[:, 0] > 1) & (boxes[:, 3] - boxes[:, 1] > 1)
            idx = np.flatnonzero(valid)
            keep_idx = idx[nms(boxes[idx], scores[idx], iou=p.final_iou)] if len(idx) else idx
            for i in keep_idx:
                out.append(Label(box_xyxy=tuple(float(v) for v in boxes[i]), score=float(scores[i]),
                                 fruit_prob=None if probs is None else float(probs[i]), level=int(levels[i])))
        return out


@dataclass
class Rois:
    """A frame's ROIs before the final threshold and NMS (probs None without the head)."""

    boxes: np.ndarray  # (N, 4) xyxy
    scores: np.ndarray  # (N,) NCC values
    levels: np.ndarray  # (N,) pyramid level of each ROI's candidate
    probs: np.ndarray | None  # (N,) the head's fruit probability
