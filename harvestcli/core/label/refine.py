"""Box refinement by normalised cross-correlation with an average-apple template (scale and offset, no rotation).

The template is the mean foreground map of the seed images' apple boxes, each resized to TEMPLATE_PX square
with a margin of TEMPLATE_MARGIN box sizes on every side (so it holds the fall-off to background). A ROI's
search region of the foreground map is resized so the nominal template is WORK_PX wide, then
cv2.matchTemplate(TM_CCOEFF_NORMED) runs at every scale of SCALES; the best (scale, offset) gives the refined
box. The search runs up to PASSES times, each from the previous pass's box (coarse to fine: a box that starts
far off moves most of the way in the first pass and settles in the second); a pass is kept only when it raises
the NCC value, and the best NCC value is the label's score. Measured on held-out orchard tiles
(benchmarks/label_bench.py): two passes with a 0.15 offset reach IoU >= 0.5 for ~10 % more candidates than one
pass with 0.3; a wider scale range moves good boxes off their fruit more often than it rescues bad ones; 7
scales over 0.8-1.25 (steps of ~7 %) beat 5 over 0.75-1.3 (mean per-image F1 on the fit images 0.548 -> 0.577).
"""

from __future__ import annotations

import numpy as np

TEMPLATE_PX = 32
TEMPLATE_MARGIN = 0.25
WORK_PX = 24
SCALES: tuple[float, ...] = (0.8, 0.87, 0.93, 1.0, 1.07, 1.15, 1.25)
SEARCH_OFFSET = 0.15  # the search region reaches this many box sizes beyond the largest template
PASSES = 2


def disc_template(size: int = TEMPLATE_PX, margin: float = TEMPLATE_MARGIN) -> np.ndarray:
    """A flat disc filling the inner box: the template when no seed boxes are usable."""
    yy, xx = np.mgrid[:size, :size]
    c = (size - 1) / 2.0
    r = size / (2.0 * (1.0 + 2.0 * margin))
    return (((xx - c) ** 2 + (yy - c) ** 2) <= r * r).astype(np.float32)


def _crop_resized(fg: np.ndarray, box_xyxy: tuple[float, float, float, float], size: int) -> np.ndarray:
    """The box region of a foreground map (zero outside the map), resized to size x size."""
    import cv2

    x0, y0, x1, y1 = box_xyxy
    w, h = max(x1 - x0, 1e-3), max(y1 - y0, 1e-3)
    # an affine warp handles sub-pixel boxes and boxes reaching past the border (zero padding)
    m = np.array([[size / w, 0.0, -x0 * size / w], [0.0, size / h, -y0 * size / h]], np.float32)
    return cv2.warpAffine(fg, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def build_template(fg_maps: list[np.ndarray], boxes_per_image: list[np.ndarray], *, map_scale: int) -> np.ndarray:
    """Average of the seed boxes' foreground maps (boxes in full-resolution pixels, maps at 1/map_scale)."""
    acc = np.zeros((TEMPLATE_PX, TEMPLATE_PX), np.float64)
    n = 0
    for fg, boxes in zip(fg_maps, boxes_per_image):
        H, W = fg.shape[0] * map_scale, fg.shape[1] * map_scale
        for x0, y0, x1, y1 in boxes:
            w, h = x1 - x0, y1 - y0
            if min(w, h) < 16 or x0 < 1 or y0 < 1 or x1 > W - 1 or y1 > H - 1:
                continue  # too small to say much, or cut by the image edge
            m = TEMPLATE_MARGIN
            outer = ((x0 - m * w) / map_scale, (y0 - m * h) / map_scale, (x1 + m * w) / map_scale,
                     (y1 + m * h) / map_scale)
            acc += _crop_resized(fg, outer, TEMPLATE_PX)
            n += 1
    if n < 3 or acc.max() <= 0:
        return disc_template()
    t = (acc / n).astype(np.float32)
    return t / t.max()


def refine_box(fg: np.ndarray, box_xyxy: tuple[float, float, float, float], template: np.ndarray, *,
               map_scale: int, passes: int = PASSES) -> tuple[tuple[float, float, float, float], float]:
    """(refined box in full-resolution pixels, NCC score in [-1, 1]) for one ROI, after `passes` searches."""
    best_box, best_score = _search(fg, box_xyxy, template, map_scale=map_scale)
    for _ in range(max(1, passes) - 1):
        box, score = _search(fg, best_box, template, map_scale=map_scale)
        if score <= best_score:  # the search grid moved with the box; keep the better match
            break
        best_box, best_score = box, score
    return best_box, best_score


def _search(fg: np.ndarray, box_xyxy: tuple[float, float, float, float], template: np.ndarray, *,
            map_scale: int) -> tuple[tuple[float, float, float, float], float]:
    """One search over SCALES and offsets around the box."""
    import cv2

    x0, y0, x1, y1 = (v / map_scale for v in box_xyxy)
    w, h = max(x1 - x0, 1.0 / map_scale), max(y1 - y0, 1.0 / map_scale)
    m = TEMPLATE_MARGIN
    tw, th = w * (1 + 2 * m), h * (1 + 2 * m)  # nominal template extent in map pixels
    reach = max(SCALES) + 2 * SEARCH_OFFSET
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    sw, sh = tw * reach, th * reach
    region = (cx - sw / 2, cy - sh / 2, cx + sw / 2, cy + sh / 2)
    k = WORK_PX / max(tw, th)  # map pixels → work pixels
    size_w, size_h = max(1, round(sw * k)), max(1, round(sh * k))
    mtx = np.array([[k, 0.0, -region[0] * k], [0.0, k, -region[1] * k]], np.float32)
    search = cv2.warpAffine(fg, mtx, (size_w, size_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0)
    best = (-2.0, None)
    if float(search.max()) <= 0:
        return box_xyxy, 0.0
    for s in SCALES:
        tpl_w, tpl_h = max(3, round(tw * k * s)), max(3, round(th * k * s))
        if tpl_w > size_w or tpl_h > size_h:
            continue
        tpl = cv2.resize(template, (tpl_w, tpl_h), interpolation=cv2.INTER_AREA)
        res = cv2.matchTemplate(search, tpl, cv2.TM_CCOEFF_NORMED)
        res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
        _, val, _, loc = cv2.minMaxLoc(res)
        if val > best[0]:
            best = (float(val), (loc[0], loc[1], tpl_w, tpl_h))
    if best[1] is None:
        return box_xyxy, 0.0
    lx, ly, tpl_w, tpl_h = best[1]
    # template rectangle in work pixels → map pixels → inner box (strip the margin) → full resolution
    ox, oy = region[0] + lx / k, region[1] + ly / k
    ow, oh = tpl_w / k, tpl_h / k
    bw, bh = ow / (1 + 2 * m), oh / (1 + 2 * m)
    bx, by = ox + m * bw, oy + m * bh
    s = map_scale
    return (bx * s, by * s, (bx + bw) * s, (by + bh) * s), best[0]


def ncc_at(fg: np.ndarray, box_xyxy: tuple[float, float, float, float], template: np.ndarray, *,
           map_scale: int) -> float:
    """The NCC value of the template laid exactly over the box (no search): the score of a box that moved after
    its refinement (the ROI head's regression)."""
    import cv2

    x0, y0, x1, y1 = box_xyxy
    w, h = max(x1 - x0, 1e-3), max(y1 - y0, 1e-3)
    m = TEMPLATE_MARGIN
    outer = ((x0 - m * w) / map_scale, (y0 - m * h) / map_scale, (x1 + m * w) / map_scale, (y1 + m * h) / map_scale)
    region = _crop_resized(fg, outer, template.shape[0])
    if float(region.max()) <= 0:
        return 0.0
    value = float(cv2.matchTemplate(region, template.astype(np.float32), cv2.TM_CCOEFF_NORMED)[0, 0])
    return value if np.isfinite(value) else 0.0
