"""Fruit centres: connected foreground patches per pyramid level, circle Hough inside each patch, anchor boxes.

Patch sizes: the thesis keeps patches of 250-2000 px. Here that band is in full-resolution pixels at the finest
level (1/4) and grows 4x per coarser level, so each level looks after its own band of fruit sizes: in that
level's own pixels every level keeps 250/16 .. 2000/16 px (about 16..125), i.e. fruit from ~18 px (at 1/4)
to ~200 px (at 1/16) across in the full image. `patch_area_px` sets the band.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HOUGH_WORK_DIAMETER_PX = 48  # a patch is resized so its equivalent circle is this wide before the Hough pass
# accumulator threshold of cv2.HoughCircles at that working size: 8 votes finds the arcs of fruits that the
# foreground map shows only in part (a lit crescent, a fruit half behind a leaf); on held-out orchard tiles
# it lifts the candidates at IoU >= 0.5 with a fruit from 43 % to 52 % (12 votes), the ROI filter and the
# NCC score deal with the extra false circles
HOUGH_VOTES = 8


@dataclass(frozen=True, kw_only=True)
class Candidate:
    """A circle in full-resolution pixels, from pyramid level `level`, `score` = mean foreground inside."""

    cx: float
    cy: float
    r: float
    level: int
    score: float

    @property
    def box_xyxy(self) -> tuple[float, float, float, float]:
        return self.cx - self.r, self.cy - self.r, self.cx + self.r, self.cy + self.r


def level_area_range(patch_area_px: tuple[float, float], *, finest_scale: int) -> tuple[float, float]:
    """The patch-area band in a level's own pixels (the same at every level, see the module docstring)."""
    k = float(finest_scale * finest_scale)
    return patch_area_px[0] / k, patch_area_px[1] / k


def foreground_mask(fg_map: np.ndarray) -> np.ndarray:
    """uint8 0/1 mask of a level's foreground map: gaps closed, enclosed holes (highlights, rings) filled."""
    import cv2

    mask = (fg_map > 0).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    # holes = background pixels that a flood fill from the border cannot reach
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    reach = padded.copy()
    cv2.floodFill(reach, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    return (reach[1:-1, 1:-1] != 2).astype(np.uint8)


def _hough_in_patch(fg_crop: np.ndarray, patch_mask: np.ndarray, *, r_eq: float) -> list[tuple[float, float, float]]:
    """Circles (x, y, r) in crop pixels found by cv2.HoughCircles on the patch's foreground map."""
    import cv2

    f = HOUGH_WORK_DIAMETER_PX / max(2.0 * r_eq, 1.0)
    h, w = fg_crop.shape
    work = cv2.resize((fg_crop * patch_mask * 255.0).astype(np.uint8), (max(8, round(w * f)), max(8, round(h * f))),
                      interpolation=cv2.INTER_LINEAR)
    work = cv2.GaussianBlur(work, (5, 5), 1.5)
    r_work = r_eq * f
    circles = cv2.HoughCircles(
        work, cv2.HOUGH_GRADIENT, dp=1.0, minDist=max(4.0, 0.7 * r_work), param1=60, param2=HOUGH_VOTES,
        minRadius=max(3, int(0.45 * r_work)), maxRadius=max(4, int(1.15 * r_work)),
    )
    if circles is None:
        return []
    out = []
    for x, y, r in circles[0]:
        xi, yi = int(x / f), int(y / f)
        if 0 <= yi < h and 0 <= xi < w and patch_mask[yi, xi]:
            out.append((float(x) / f, float(y) / f, float(r) / f))
    return out


def level_candidates(fg_map: np.ndarray, *, scale: int, level: int,
                     area_range: tuple[float, float], use_hough: bool = True) -> list[Candidate]:
    """Candidates of one pyramid level (coordinates scaled back to the full image)."""
    import cv2

    mask = foreground_mask(fg_map)
    n, lab, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out: list[Candidate] = []
    lo, hi = area_range
    H, W = mask.shape
    for i in range(1, n):
        area = stats[i, cv2.CC_STAT_AREA]
        if area < lo or area > hi:
            continue
        x, y, w, h = (int(v) for v in stats[i, :4])
        m = 2
        x0, y0, x1, y1 = max(0, x - m), max(0, y - m), min(W, x + w + m), min(H, y + h + m)
        patch = (lab[y0:y1, x0:x1] == i).astype(np.float32)
        crop = fg_map[y0:y1, x0:x1]
        r_eq = float(np.sqrt(area / np.pi))
        circles = _hough_in_patch(crop, patch, r_eq=r_eq) if use_hough else []
        # the patch itself is always an anchor too (the whole fruit when Hough splits it wrongly or finds nothing)
        circles.append((x + w / 2.0 - x0, y + h / 2.0 - y0, 0.5 * max(w, h)))
        for cx, cy, r in circles:
            yy, xx = np.ogrid[:patch.shape[0], :patch.shape[1]]
            inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
            score = float((crop * patch)[inside].mean()) if inside.any() else 0.0
            # level pixel centres → full-resolution pixel coordinates
            out.append(Candidate(cx=(cx + x0 + 0.5) * scale, cy=(cy + y0 + 0.5) * scale, r=r * scale,
                                 level=level, score=score))
    return out


def nms(boxes_xyxy: np.ndarray, scores: np.ndarray, *, iou: float) -> np.ndarray:
    """Indices kept by cv2.dnn.NMSBoxes (boxes as x0, y0, x1, y1), best score first."""
    import cv2

    if len(boxes_xyxy) == 0:
        return np.zeros(0, np.int64)
    xywh = [[float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])] for b in boxes_xyxy]
    # NMSBoxes wants non-negative scores; shift them (the order, all that NMS uses, is kept)
    scores = np.asarray(scores, np.float64)
    shifted = scores - min(0.0, float(scores.min()))
    keep = cv2.dnn.NMSBoxes(xywh, [float(s) for s in shifted], 0.0, float(iou))
    return np.asarray(keep, np.int64).reshape(-1)


def find_candidates(fg_maps: list[np.ndarray], *, scales: tuple[int, ...], patch_area_px: tuple[float, float],
                    image_size_wh: tuple[int, int], merge_iou: float = 0.7, use_hough: bool = True) -> list[Candidate]:
    """Candidates of every level merged by NMS, clipped to the image."""
    area_range = level_area_range(patch_area_px, finest_scale=scales[0])
    cands: list[Candidate] = []
    for level, (fg, s) in enumerate(zip(fg_maps, scales)):
        cands.extend(level_candidates(fg, scale=s, level=level, area_range=area_range, use_hough=use_hough))
    if not cands:
        return []
    W, H = image_size_wh
    boxes = np.array([c.box_xyxy for c in cands], np.float64)
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, W)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, H)
    keep = nms(boxes, np.array([c.score for c in cands]), iou=merge_iou)
    return [cands[i] for i in keep]
