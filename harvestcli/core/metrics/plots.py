"""PR-curve and F1-vs-confidence charts drawn with OpenCV (Hershey fonts: nothing to download).

Each function returns an (H, W, 3) uint8 RGB image; the caller writes it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from harvestcli.core.metrics.detection import ConfCurves

_W, _H = 720, 540
_LEFT, _RIGHT, _TOP, _BOTTOM = 70, 24, 52, 60
# RGB
_COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189), (140, 86, 75)]
_GREY = (200, 200, 200)
_BLACK = (20, 20, 20)


def _canvas() -> np.ndarray:
    return np.full((_H, _W, 3), 255, dtype=np.uint8)


def _xy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    px = _LEFT + np.clip(x, 0, 1) * (_W - _LEFT - _RIGHT)
    py = _H - _BOTTOM - np.clip(y, 0, 1) * (_H - _TOP - _BOTTOM)
    return np.stack([px, py], axis=1).round().astype(np.int32)


def _text(img: np.ndarray, text: str, org: tuple[int, int], *, scale: float = 0.5, colour=_BLACK, thick: int = 1) -> None:
    import cv2

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def _axes(img: np.ndarray, *, title: str, xlabel: str, ylabel: str) -> None:
    import cv2

    for t in np.linspace(0, 1, 11):
        (x0, y0), = _xy(np.array([t]), np.array([0.0]))
        (x1, y1), = _xy(np.array([t]), np.array([1.0]))
        cv2.line(img, (x0, y0), (x1, y1), _GREY, 1)
        _text(img, f"{t:.1f}", (x0 - 12, y0 + 18), scale=0.4)
        (a0, b0), = _xy(np.array([0.0]), np.array([t]))
        (a1, b1), = _xy(np.array([1.0]), np.array([t]))
        cv2.line(img, (a0, b0), (a1, b1), _GREY, 1)
        _text(img, f"{t:.1f}", (a0 - 34, b0 + 5), scale=0.4)
    (x0, y0), (x1, y1) = _xy(np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    cv2.rectangle(img, (x0, y1), (x1, y0), _BLACK, 1)
    _text(img, title, (_LEFT, 30), scale=0.6, thick=1)
    _text(img, xlabel, ((_LEFT + _W - _RIGHT) // 2 - 30, _H - 18))
    _text(img, ylabel, (8, _TOP - 10), scale=0.45)


def _polyline(img: np.ndarray, x: np.ndarray, y: np.ndarray, colour, thick: int = 2) -> None:
    import cv2

    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 1:
        return
    # Draw each finite run separately so undefined stretches stay blank.
    idx = np.flatnonzero(ok)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    for run in runs:
        pts = _xy(x[run], y[run])
        if len(pts) == 1:
            cv2.circle(img, tuple(int(v) for v in pts[0]), 2, colour, -1)
        else:
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, thick, cv2.LINE_AA)


def _legend(img: np.ndarray, items: Sequence[tuple[str, tuple[int, int, int]]]) -> None:
    import cv2

    x, y = _W - _RIGHT - 250, _TOP + 20
    for label, colour in items:
        cv2.line(img, (x, y - 4), (x + 24, y - 4), colour, 3)
        _text(img, label, (x + 32, y), scale=0.45)
        y += 20


def pr_curve_image(curves: ConfCurves, *, category_names: Mapping[int, str], iou_thr: float,
                   ap50: float | None, conf_thr: float, operating_points: Mapping[int, tuple[float, float]]) -> np.ndarray:
    """Precision against recall per category (pooled over images, all predictions ranked by score); the
    interpolated envelope is drawn solid, the raw curve thin, and the point at `conf_thr` as a dot."""
    import cv2

    img = _canvas()
    ap_txt = f"  AP50 {ap50:.3f}" if ap50 is not None else ""
    _axes(img, title=f"Precision-recall, IoU >= {iou_thr:.2f}{ap_txt}", xlabel="recall", ylabel="precision")
    legend = []
    for k, (cat, (rec, prec)) in enumerate(sorted(curves.pr_curves.items())):
        colour = _COLOURS[k % len(_COLOURS)]
        if len(rec):
            env = np.maximum.accumulate(prec[::-1])[::-1]
            r = np.concatenate([[0.0], rec, [rec[-1]]])
            p = np.concatenate([[env[0]], env, [0.0]])
            # a step curve: each precision level holds until the next recall
            rs = np.repeat(r, 2)[1:]
            ps = np.repeat(p, 2)[:-1]
            _polyline(img, rec, prec, tuple(int(c * 0.5 + 127) for c in colour), thick=1)
            _polyline(img, rs, ps, colour, thick=2)
        if cat in operating_points:
            (px, py), = _xy(np.array([operating_points[cat][0]]), np.array([operating_points[cat][1]]))
            cv2.circle(img, (int(px), int(py)), 6, colour, -1)
        legend.append((f"{category_names.get(cat, cat)} (dot: conf {conf_thr:.2f})", colour))
    if not curves.pr_curves:
        _text(img, "no ground truth", (_W // 2 - 60, _H // 2))
    _legend(img, legend)
    return img


def f1_conf_image(curves: ConfCurves, *, conf_thr: float) -> np.ndarray:
    """Per-image mean F1 (the thesis's), pooled F1, mean precision and recall against the confidence threshold."""
    import cv2

    img = _canvas()
    best = (f"  best F1 {curves.best_f1:.3f} at conf {curves.best_conf:.2f}"
            if curves.best_f1 is not None and curves.best_conf is not None else "")
    _axes(img, title=f"F1 vs confidence{best}", xlabel="confidence threshold", ylabel="metric")
    series = [("F1 (per-image mean)", curves.f1, _COLOURS[0], 3), ("F1 pooled", curves.f1_pooled, _COLOURS[3], 2),
              ("precision (mean)", curves.precision, _COLOURS[2], 1), ("recall (mean)", curves.recall, _COLOURS[1], 1)]
    for _, y, colour, thick in series:
        _polyline(img, curves.conf, y, colour, thick=thick)
    if curves.best_conf is not None:
        (x0, y0), (x1, y1) = _xy(np.array([curves.best_conf, curves.best_conf]), np.array([0.0, 1.0]))
        cv2.line(img, (x0, y0), (x1, y1), _COLOURS[0], 1, cv2.LINE_AA)
    (x0, y0), (x1, y1) = _xy(np.array([conf_thr, conf_thr]), np.array([0.0, 1.0]))
    for yy in range(y1, y0, 8):
        cv2.line(img, (x0, yy), (x0, min(yy + 4, y0)), _BLACK, 1)
    _legend(img, [(label, colour) for label, _, colour, _ in series] + [(f"--conf {conf_thr:.2f} (dashed)", _BLACK)])
    return img
