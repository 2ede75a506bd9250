"""Training pictures (issue #27): results.csv/results.png each epoch, pr_curve.png, f1_conf.png and val_batch.jpg
at the end, drawn with OpenCV."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import numpy as np

from harvestcli.core.train import plots
from harvestcli.core.train.config import TrainConfig
from harvestcli.core.train.detector import train

TINY = dict(epochs=2, batch=2, imgsz=64, width=0.25, warmup_iters=2, threads=1, val_fraction=0.34, seed=1)


def _rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img[..., ::-1]


def _csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def _dots(panel: np.ndarray) -> int:
    """The points drawn in one chart: blobs of exactly the marker colour."""
    mask = np.all(panel == np.array(plots.MARKER, np.uint8), axis=2).astype(np.uint8)
    n, _ = cv2.connectedComponents(mask)
    return n - 1


def _check_results(out: Path, *, dasnet: bool) -> list[dict[str, str]]:
    """results.png has the layout results.csv implies, one dot per epoch with a value in each chart."""
    header, rows = _csv(out / "results.csv")
    series = plots.results_series(dasnet=dasnet)
    assert header == ["epoch"] + [k for k, _ in series]
    metric_keys = {k for k, _ in plots.METRIC_SERIES + plots.SEG_METRIC_SERIES}
    losses = [k for k, _ in series if k not in metric_keys]
    metrics = [k for k, _ in series if k in metric_keys]
    img = _rgb(out / "results.png")
    assert img.shape == (plots.HEADER_H + 2 * plots.PANEL_H, plots.PANEL_W * max(len(losses), len(metrics)), 3)
    for gi, keys in enumerate((losses, metrics)):
        for ci, key in enumerate(keys):
            y0, x0 = plots.HEADER_H + gi * plots.PANEL_H, ci * plots.PANEL_W
            want = sum(1 for r in rows if r[key] != "")
            assert _dots(img[y0:y0 + plots.PANEL_H, x0:x0 + plots.PANEL_W]) == want, key
    return rows


def test_two_epoch_training_draws_results_pr_curve_and_val_batch(tmp_path, tiny_dataset):
    out = tmp_path / "run"
    summary = train(TrainConfig(data=[str(tiny_dataset)], out=str(out), **TINY))
    rows = _check_results(out, dasnet=False)
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert all(r["loss"] and r["f1"] and r["ap50"] for r in rows)  # one point per epoch in every chart
    # the same numbers as metrics.csv
    _, metrics_rows = _csv(out / "metrics.csv")
    assert [(r["loss"], r["f1"]) for r in rows] == [(r["loss"], r["f1"]) for r in metrics_rows]
    for name in ("pr_curve.png", "f1_conf.png"):
        assert _rgb(out / name).shape == (540, 720, 3), name
    n_val = summary["val_images"]
    cols = math.ceil(math.sqrt(n_val))
    assert _rgb(out / "val_batch.jpg").shape == (math.ceil(n_val / cols) * plots.BATCH_TILE,
                                                 cols * plots.BATCH_TILE, 3)
    assert summary["plots"] == [str(out / n) for n in ("results.png", "pr_curve.png", "f1_conf.png",
                                                       "val_batch.jpg")]
    assert not list(out.glob(".*tmp*"))  # written atomically: no temporary files left


def test_dasnet_results_chart_mask_and_branch_iou(tmp_path):
    from tests.core.nn.test_dasnet import make_seg_dataset

    synth = make_seg_dataset(tmp_path / "s", n=2)
    out = tmp_path / "run"
    train(TrainConfig(data=[str(synth)], val=[str(synth)], out=str(out), model="dasnet-v2", epochs=2, batch=2,
                      imgsz=64, width=0.25, warmup_iters=1, threads=1, seed=0))
    rows = _check_results(out, dasnet=True)
    assert all(r["iou_branch"] != "" for r in rows)  # iou_mask stays blank while no box matches at --conf
    for name in ("pr_curve.png", "f1_conf.png", "val_batch.jpg"):
        assert (out / name).is_file(), name


def test_results_image_marks_the_best_epoch_and_skips_missing_values():
    rows = [{"epoch": 1, "loss": 3.0, "loss_box": 1.0, "loss_obj": 1.5, "loss_cls": 0.5, "f1": 0.2, "ap50": None},
            {"epoch": 2, "loss": 2.0, "loss_box": 0.8, "loss_obj": 1.0, "loss_cls": 0.2, "f1": 0.6, "ap50": 0.5},
            {"epoch": 3, "loss": 1.5, "loss_box": 0.7, "loss_obj": 0.6, "loss_cls": 0.2, "f1": 0.4, "ap50": 0.45}]
    metric_keys = ("f1", "ap50")
    img = plots.results_image(rows, series=plots.results_series(dasnet=False), best_epoch=2, metric_keys=metric_keys)
    ap = img[plots.HEADER_H + plots.PANEL_H:, plots.PANEL_W:2 * plots.PANEL_W]
    assert _dots(ap) == 2  # AP50 unmeasured in epoch 1
    best = np.all(img == np.array(plots._BEST, np.uint8), axis=2)
    assert best[:, :plots.PANEL_W].any() and best[:, 3 * plots.PANEL_W:].any()  # the best epoch in each chart


def test_val_batch_draws_ground_truth_white_and_predictions_green(tmp_path):
    from harvestcli.core.records import Annotation, Dataset, ImageEntry

    img = np.full((100, 200, 3), (40, 90, 40), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    gt = Dataset(images=[ImageEntry(id=1, file_name="a.png", width=200, height=100)],
                 annotations=[Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(10, 10, 40, 40))],
                 categories=[{"id": 1, "name": "apple"}], root=tmp_path)
    pred = Dataset(images=gt.images, categories=gt.categories, root=tmp_path,
                   annotations=[Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(120, 40, 50, 50), score=0.9),
                                Annotation(id=2, image_id=1, category_id=1, bbox_xywh=(60, 60, 30, 30), score=0.1)])
    out = plots.val_batch_image(gt, pred, conf_thr=0.5, tile=200)
    assert out.shape == (200, 200, 3)
    green = np.all(out == np.array(plots.PRED_COLOUR, np.uint8), axis=2)
    white = np.all(out == 255, axis=2)
    assert white[10:51, 10:51].any() and not white[60:100, 110:200].any()
    assert green[40:91, 120:171].any() and not green[60:91, 60:91].any()  # below --conf: not drawn


def test_resumed_run_draws_the_validation_pictures_with_best_pt(tmp_path, tiny_dataset):
    """A --resume whose best epoch ran before it has no predictions of that epoch in memory: the pictures come
    from validating best.pt's weights once more."""
    out = tmp_path / "run"
    cfg = {**TINY, "epochs": 1}
    train(TrainConfig(data=[str(tiny_dataset)], out=str(out), **cfg))
    first = {n: (out / n).read_bytes() for n in ("pr_curve.png", "f1_conf.png", "val_batch.jpg")}
    for n in first:
        (out / n).unlink()
    summary = train(TrainConfig(data=[str(tiny_dataset)], out=str(out), **cfg), resume=True)
    assert summary["plots"] == [str(out / n) for n in ("results.png", "pr_curve.png", "f1_conf.png",
                                                       "val_batch.jpg")]
    assert {n: (out / n).read_bytes() for n in first} == first  # the same predictions as the best epoch's
