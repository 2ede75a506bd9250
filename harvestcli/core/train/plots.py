"""Training pictures, as Ultralytics users know them, drawn with OpenCV and NumPy (Hershey fonts: nothing to
download), each written atomically into the run folder:

- every epoch, `results.csv` (one row per epoch: the training loss and its terms, validation F1 and AP50, for
  DaSNet the mask and branch IoU: the same numbers as metrics.csv, only the plotted columns) and `results.png`
  (one small chart per column against epoch, one dot per epoch with a value, the best epoch dashed);
- at the end, on the validation set with the best epoch's weights: `pr_curve.png` and `f1_conf.png` (the charts
  `harvest evaluate` draws, `harvestcli.core.metrics.plots`) and `val_batch.jpg` (up to 16 validation images,
  predictions at `conf_thr` in green, ground truth in white).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.metrics.plots import _BLACK, _GREY, _text

# (column, chart title); DaSNet adds its terms and IoUs
LOSS_SERIES = (("loss", "train loss"), ("loss_box", "train box loss"), ("loss_obj", "train obj loss"),
               ("loss_cls", "train cls loss"))
SEG_LOSS_SERIES = (("loss_mask", "train mask loss"), ("loss_sem", "train sem loss"))
METRIC_SERIES = (("f1", "val F1"), ("ap50", "val AP50"))
SEG_METRIC_SERIES = (("iou_mask", "val mask IoU"), ("iou_branch", "val branch IoU"))
RESULTS_NAME, RESULTS_CSV = "results.png", "results.csv"
PR_NAME, F1_NAME, BATCH_NAME = "pr_curve.png", "f1_conf.png", "val_batch.jpg"

PANEL_W, PANEL_H = 300, 220
HEADER_H = 34
_L, _R, _T, _B = 54, 12, 28, 34  # margins inside a panel
# RGB; each dot is a filled circle of exactly MARKER (no anti-aliasing), found nowhere else in the picture
MARKER = (31, 119, 180)
_LINE = (140, 185, 220)
_BEST = (255, 127, 14)
BATCH_TILE = 320
MAX_BATCH_IMAGES = 16
GT_COLOUR, PRED_COLOUR = (255, 255, 255), (0, 220, 0)


def results_series(*, dasnet: bool) -> tuple[tuple[str, str], ...]:
    """The charts of results.png, losses first: (column, title)."""
    return LOSS_SERIES + (SEG_LOSS_SERIES if dasnet else ()) + METRIC_SERIES + (SEG_METRIC_SERIES if dasnet else ())


def _value(row: dict[str, Any], key: str) -> float:
    v = row.get(key)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def _ticks(lo: float, hi: float, n: int = 4) -> list[tuple[float, str]]:
    """n + 1 evenly spaced values from lo to hi, labelled with the decimals that tell them apart."""
    step = (hi - lo) / n
    decimals = max(0, min(6, 1 - math.floor(math.log10(step)))) if step > 0 else 3
    return [(float(t), f"{t:.{decimals}f}") for t in np.linspace(lo, hi, n + 1)]


def _panel(img: np.ndarray, ox: int, oy: int, *, title: str, epochs: np.ndarray, values: np.ndarray,
           unit_range: bool, best_epoch: int | None) -> None:
    import cv2

    x0, x1 = ox + _L, ox + PANEL_W - _R
    y0, y1 = oy + _T, oy + PANEL_H - _B  # top, bottom
    e_lo, e_hi = (float(epochs.min()), float(epochs.max())) if len(epochs) else (1.0, 1.0)
    if e_hi - e_lo < 1:
        e_lo, e_hi = e_lo - 0.5, e_hi + 0.5
    ok = np.isfinite(values)
    if unit_range:
        v_lo, v_hi = 0.0, 1.0
    elif ok.any():
        v_lo, v_hi = float(values[ok].min()), float(values[ok].max())
        pad = (v_hi - v_lo) * 0.08 or max(abs(v_hi) * 0.1, 1e-3)
        v_lo, v_hi = v_lo - pad, v_hi + pad
    else:
        v_lo, v_hi = 0.0, 1.0

    def px(e):
        return np.round(x0 + (np.asarray(e, float) - e_lo) / (e_hi - e_lo) * (x1 - x0)).astype(np.int32)

    def py(v):
        return np.round(y1 - (np.asarray(v, float) - v_lo) / (v_hi - v_lo) * (y1 - y0)).astype(np.int32)

    for t, label in _ticks(v_lo, v_hi):
        (yy,) = py([t])
        cv2.line(img, (x0, int(yy)), (x1, int(yy)), _GREY, 1)
        _text(img, label, (ox + 4, int(yy) + 4), scale=0.35)
    step = max(1, int(math.ceil((e_hi - e_lo) / 6)))
    for e in range(int(math.ceil(e_lo)), int(math.floor(e_hi)) + 1, step):
        (xx,) = px([e])
        cv2.line(img, (int(xx), y1), (int(xx), y1 + 4), _BLACK, 1)
        _text(img, str(e), (int(xx) - 4 * len(str(e)), y1 + 17), scale=0.35)
    _text(img, "epoch", ((x0 + x1) // 2 - 18, oy + PANEL_H - 5), scale=0.35)
    _text(img, title, (x0, oy + 18), scale=0.45)
    cv2.rectangle(img, (x0, y0), (x1, y1), _BLACK, 1)
    best = best_epoch is not None and e_lo <= best_epoch <= e_hi
    if best:
        (bx,) = px([best_epoch])
        for yy in range(y0, y1, 8):
            cv2.line(img, (int(bx), yy), (int(bx), min(yy + 4, y1)), _BEST, 2)
    if ok.any():
        idx = np.flatnonzero(ok)
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):  # unmeasured epochs stay blank
            if len(run) > 1:
                pts = np.stack([px(epochs[run]), py(values[run])], axis=1)
                cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, _LINE, 2, cv2.LINE_AA)
        for e, v in zip(epochs[ok], values[ok]):
            centre = (int(px([e])[0]), int(py([v])[0]))
            if best and e == best_epoch:
                cv2.circle(img, centre, 7, _BEST, 2, cv2.LINE_AA)
            cv2.circle(img, centre, 3, MARKER, -1, cv2.LINE_8)
    else:
        _text(img, "no values", ((x0 + x1) // 2 - 30, (y0 + y1) // 2), scale=0.4)


def results_image(rows: Sequence[dict[str, Any]], *, series: Sequence[tuple[str, str]], best_epoch: int | None,
                  metric_keys: Sequence[str] = ()) -> np.ndarray:
    """The charts of `series` against epoch, losses in the first row, validation metrics (`metric_keys`, drawn
    on 0..1) in the second; (H, W, 3) uint8 RGB."""
    losses = [s for s in series if s[0] not in metric_keys]
    metrics = [s for s in series if s[0] in metric_keys]
    grid = [r for r in (losses, metrics) if r]
    cols = max(len(r) for r in grid)
    img = np.full((HEADER_H + PANEL_H * len(grid), PANEL_W * cols, 3), 255, np.uint8)
    epochs = np.array([_value(r, "epoch") for r in rows], float)
    best = ""
    if best_epoch is not None:
        row = next((r for r in rows if r.get("epoch") == best_epoch), {})
        f1 = _value(row, "f1")
        best = f"; best epoch {best_epoch} (dashed)" + ("" if math.isnan(f1) else f", val F1 {f1:.3f}")
    _text(img, f"harvest train: {len(rows)} epochs{best}", (10, 23), scale=0.55)
    for gi, line in enumerate(grid):
        for ci, (key, title) in enumerate(line):
            _panel(img, ci * PANEL_W, HEADER_H + gi * PANEL_H, title=title, epochs=epochs,
                   values=np.array([_value(r, key) for r in rows], float), unit_range=key in metric_keys,
                   best_epoch=best_epoch)
    return img


def write_results(out: str | Path, rows: Sequence[dict[str, Any]], *, best_epoch: int | None, dasnet: bool) -> None:
    """RUN/results.csv and RUN/results.png (each atomically) from the epochs' rows (metrics.csv's)."""
    from harvestcli.core.io.images import write_image
    from harvestcli.core.train.run_folder import write_csv

    series = results_series(dasnet=dasnet)
    metric_keys = [k for k, _ in METRIC_SERIES + SEG_METRIC_SERIES]
    write_csv(Path(out) / RESULTS_CSV, list(rows), columns=("epoch",) + tuple(k for k, _ in series))
    write_image(Path(out) / RESULTS_NAME, results_image(rows, series=series, best_epoch=best_epoch,
                                                        metric_keys=metric_keys))


# -- the validation set, at the end -------------------------------------------------------------------------------

def _boxes_by_image(ds) -> dict[int, list[Any]]:
    by: dict[int, list[Any]] = {}
    for a in ds.annotations:
        by.setdefault(a.image_id, []).append(a)
    return by


def val_batch_image(gt, pred, *, conf_thr: float, max_images: int = MAX_BATCH_IMAGES,
                    tile: int = BATCH_TILE) -> np.ndarray:
    """A grid of the first `max_images` validation images, each fitted into a `tile` square: ground-truth boxes
    white, predictions scoring at least `conf_thr` green with their score."""
    import cv2

    from harvestcli.core.nn.data.detection import read_rgb, resolve_image_path

    images = sorted(gt.images, key=lambda im: im.id)[:max_images]
    n = max(1, len(images))
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    canvas = np.full((rows * tile, cols * tile, 3), 114, np.uint8)
    gt_by, pred_by = _boxes_by_image(gt), _boxes_by_image(pred)
    for k, im in enumerate(images):
        rgb = read_rgb(resolve_image_path(gt.root, im.file_name))
        h, w = rgb.shape[:2]
        s = tile / max(h, w)
        nh, nw = max(1, round(h * s)), max(1, round(w * s))
        oy, ox = (k // cols) * tile, (k % cols) * tile
        canvas[oy:oy + nh, ox:ox + nw] = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else
                                                    cv2.INTER_LINEAR)

        def rect(a, colour, thick):
            x, y, bw, bh = a.bbox_xywh
            p1 = (int(round(ox + x * s)), int(round(oy + y * s)))
            p2 = (int(round(ox + (x + bw) * s)), int(round(oy + (y + bh) * s)))
            cv2.rectangle(canvas, p1, p2, colour, thick, cv2.LINE_8)
            return p1

        for a in gt_by.get(im.id, []):
            rect(a, GT_COLOUR, 1)
        for a in pred_by.get(im.id, []):
            if a.score is not None and a.score >= conf_thr:
                p1 = rect(a, PRED_COLOUR, 2)
                _text(canvas, f"{a.score:.2f}", (p1[0] + 2, max(oy + 10, p1[1] - 3)), scale=0.35,
                      colour=PRED_COLOUR)
        cv2.rectangle(canvas, (ox, oy + tile - 18), (ox + tile - 1, oy + tile - 1), (40, 40, 40), -1)
        _text(canvas, Path(im.file_name).name[:40], (ox + 4, oy + tile - 6), scale=0.35, colour=(255, 255, 255))
        cv2.rectangle(canvas, (ox, oy), (ox + tile - 1, oy + tile - 1), (60, 60, 60), 1)
    return canvas


def write_validation_plots(out: str | Path, gt, pred, *, iou_thr: float, conf_thr: float,
                           max_dets: int) -> list[Path]:
    """RUN/pr_curve.png, RUN/f1_conf.png (as `harvest evaluate` draws them) and RUN/val_batch.jpg for the
    predictions `pred` on the validation set `gt`; returns the paths written."""
    from harvestcli.core.io.images import write_image
    from harvestcli.core.metrics import evaluate_detection
    from harvestcli.core.metrics.plots import f1_conf_image, pr_curve_image

    out = Path(out)
    ev = evaluate_detection(gt, pred, iou_thr=iou_thr, conf_thr=conf_thr, max_dets=max_dets)
    write_image(out / PR_NAME, pr_curve_image(ev.curves, category_names=ev.category_names, iou_thr=iou_thr,
                                              ap50=ev.metrics.get("ap50"), conf_thr=conf_thr,
                                              operating_points=ev.operating_points))
    write_image(out / F1_NAME, f1_conf_image(ev.curves, conf_thr=conf_thr))
    write_image(out / BATCH_NAME, val_batch_image(gt, pred, conf_thr=conf_thr), jpeg_quality=90)
    return [out / PR_NAME, out / F1_NAME, out / BATCH_NAME]


def final_plots(model, *, best_pred, best_path: Path, gt, samples, model_config, config, task) -> list[str]:
    """At the end of training, where there is a validation set and a best epoch: pr_curve.png, f1_conf.png and
    val_batch.jpg from the best epoch's validation predictions `best_pred` (kept by the loop; None where that
    epoch ran before a --resume: then the validation set once more with best.pt's weights, on a copy of
    `model`). Returns the paths of the run's pictures."""
    out = Path(config.out)
    if samples and Path(best_path).is_file():
        if best_pred is None:
            best_pred = _predict_with_best(model, best_path=best_path, gt=gt, samples=samples,
                                           model_config=model_config, config=config, task=task)
        write_validation_plots(out, gt, best_pred, iou_thr=config.iou_thr, conf_thr=config.conf_thr,
                               max_dets=config.max_dets)
    return [str(out / n) for n in (RESULTS_NAME, PR_NAME, F1_NAME, BATCH_NAME) if (out / n).is_file()]


def _predict_with_best(model, *, best_path: Path, gt, samples, model_config, config, task):
    import copy

    from harvestcli.core.nn.checkpoint import load_checkpoint
    from harvestcli.core.train.validate import validate

    best = copy.deepcopy(model)
    best.load_state_dict(load_checkpoint(best_path)["model"])
    keep: dict[str, Any] = {}
    if task:
        task.validate(best, gt=gt, model_config=model_config, keep=keep)
    else:
        validate(best, gt=gt, samples=samples, model_config=model_config, config=config, keep=keep)
    return keep["pred"]
