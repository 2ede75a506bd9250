"""Segmentation overlays (each apple in its own colour, branches in one colour, as the thesis's figures) and the
same masks as Foxglove ImageAnnotations (mask outlines as filled polygons)."""

from __future__ import annotations

import colorsys
from typing import Any

import numpy as np

BRANCH_RGB = (255, 0, 200)
ALPHA = 0.5


def instance_colours(n: int) -> np.ndarray:
    """(n, 3) uint8 distinct RGB colours (golden-ratio hues, full saturation; no magenta-ish branch hue clash)."""
    out = np.zeros((n, 3), np.uint8)
    for i in range(n):
        h = (0.13 + i * 0.618033988749895) % 1.0
        if 0.78 < h < 0.92:  # keep clear of the branch colour
            h = (h + 0.2) % 1.0
        r, g, b = colorsys.hsv_to_rgb(h, 0.9, 1.0)
        out[i] = (int(r * 255), int(g * 255), int(b * 255))
    return out


def draw_segmentation(image: np.ndarray, *, masks: np.ndarray, boxes_xyxy: np.ndarray, scores: np.ndarray,
                      semantic: np.ndarray | None, alpha: float = ALPHA) -> np.ndarray:
    """A copy of the (H, W, 3) uint8 RGB image: branch pixels (semantic == 2) tinted in one colour, each apple's
    mask in its own colour with its outline, box and score."""
    import cv2

    out = np.ascontiguousarray(image).copy()
    h, w = out.shape[:2]
    if semantic is not None:
        br = semantic == 2
        out[br] = (out[br] * (1 - alpha) + np.array(BRANCH_RGB) * alpha).astype(np.uint8)
    cols = instance_colours(len(masks))
    t = max(1, round(min(h, w) / 480))
    scale = max(0.35, min(h, w) / 1400)
    for m, c in zip(masks, cols):
        out[m] = (out[m] * (1 - alpha) + c * alpha).astype(np.uint8)
    for m, box, score, c in zip(masks, np.asarray(boxes_xyxy, np.float64), np.asarray(scores, np.float64), cols):
        col = tuple(int(v) for v in c)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, col, t, cv2.LINE_AA)
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        cv2.rectangle(out, (x0, y0), (x1, y1), col, 1, cv2.LINE_AA)
        cv2.putText(out, f"{score:.2f}", (x0 + 1, max(y0 - 2, 10)), cv2.FONT_HERSHEY_SIMPLEX, scale, col, 1,
                    cv2.LINE_AA)
    return out


def _polygons(mask: np.ndarray, *, min_area: float = 4.0, epsilon: float = 1.0) -> list[np.ndarray]:
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = []
    for c in contours:
        if cv2.contourArea(c) < min_area:
            continue
        p = cv2.approxPolyDP(c, epsilon, True).reshape(-1, 2).astype(np.float64)
        if len(p) >= 3:
            out.append(p + 0.5)  # pixel centres; Foxglove's origin is the top-left pixel's corner
    return out


def segmentation_annotations(*, masks: np.ndarray, boxes_xyxy: np.ndarray, scores: np.ndarray,
                             semantic: np.ndarray | None, stamp_ns: int) -> dict[str, Any]:
    """foxglove.ImageAnnotations: each apple's mask outline as a filled LINE_LOOP in its own colour with its score,
    branch regions as filled LINE_LOOPs in the branch colour."""
    from harvestcli.core.io.writers import foxglove as fx

    pts, texts = [], []
    if semantic is not None:
        bc = fx.color(*(v / 255 for v in BRANCH_RGB))
        fill = fx.color(bc["r"], bc["g"], bc["b"], 0.4)
        for poly in _polygons(semantic == 2, min_area=16.0, epsilon=1.5):
            pts.append(fx.points_annotation(poly, stamp_ns=stamp_ns, outline=bc, fill=fill, thickness=1.0))
    for m, box, score, c in zip(masks, boxes_xyxy, scores, instance_colours(len(masks))):
        col = fx.color(*(v / 255 for v in c))
        fill = fx.color(col["r"], col["g"], col["b"], 0.4)
        for poly in _polygons(m):
            pts.append(fx.points_annotation(poly, stamp_ns=stamp_ns, outline=col, fill=fill, thickness=2.0))
        texts.append(fx.text_annotation(f"{float(score):.2f}", position_xy=(float(box[0]), max(float(box[1]) - 2, 12.0)),
                                        stamp_ns=stamp_ns, font_size=12.0, text_color=fx.color(1, 1, 1),
                                        background=fx.color(col["r"], col["g"], col["b"], 0.6)))
    return fx.image_annotations(points=pts, texts=texts)
