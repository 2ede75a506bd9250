"""Boxes and scores drawn on a copy of an image with OpenCV; written as JPEG named after the frame key."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

BOX_RGB = (255, 48, 48)
TEXT_RGB = (255, 255, 255)


def draw_detections(image: np.ndarray, boxes_xyxy: np.ndarray, scores: np.ndarray, *,
                    labels: Sequence[str] | None = None, color_rgb: tuple[int, int, int] = BOX_RGB,
                    thickness: int | None = None) -> np.ndarray:
    """A copy of the (H, W, 3) uint8 RGB `image` with each box outlined and its score (and label) on a filled tag
    above it (inside the image when the box touches the top edge)."""
    import cv2

    out = np.ascontiguousarray(image).copy()
    h, w = out.shape[:2]
    t = thickness or max(1, round(min(h, w) / 320))
    scale = max(0.35, min(h, w) / 1200)
    for i, (box, score) in enumerate(zip(np.asarray(boxes_xyxy, np.float64), np.asarray(scores, np.float64))):
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        cv2.rectangle(out, (x0, y0), (x1, y1), color_rgb, t, cv2.LINE_AA)
        text = f"{labels[i]} {score:.2f}" if labels is not None else f"{score:.2f}"
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        ty = y0 - 2 if y0 - th - base - 2 >= 0 else min(y0 + th + base + 2, h - 1)
        cv2.rectangle(out, (x0, ty - th - base), (x0 + tw + 2, ty + 1), color_rgb, cv2.FILLED)
        cv2.putText(out, text, (x0 + 1, ty - base + 1), cv2.FONT_HERSHEY_SIMPLEX, scale, TEXT_RGB, 1, cv2.LINE_AA)
    return out


def overlay_name(key: str) -> str:
    """The overlay file name for a frame key ('color/000001.png' → 'color_000001.jpg', 'TOPIC@STAMP' made safe)."""
    from harvestcli.core.names import file_safe

    return f"{file_safe(key)}.jpg"


def write_overlay(path: str | Path, image_rgb: np.ndarray, *, quality: int = 90) -> None:
    """Write an RGB image as JPEG atomically."""
    import cv2

    from harvestcli.core.atomic import write_bytes

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("OpenCV could not encode the overlay")
    write_bytes(path, buf.tobytes())
