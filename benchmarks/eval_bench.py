"""Benchmark: harvest's evaluate core against plain pycocotools COCOeval, in the same run.

2,000 images (640x480), ~15 GT and ~30 predicted boxes each (half near a GT box, half random). Prints the
time of each, the ratio (target >= 5x) and the largest absolute difference over all AP numbers.

    python3 benchmarks/eval_bench.py [--images 2000] [--seed 0] [--repeat 1]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harvestcli.core.io.formats.coco import load_coco, read_json, results_to_dataset  # noqa: E402
from harvestcli.core.metrics import detection as det  # noqa: E402
from harvestcli.core.metrics.evaluate import evaluate, evaluate_detection  # noqa: E402

AP_KEYS = ("ap", "ap50", "ap75", "ap_small", "ap_medium", "ap_large")


def make_data(n_images: int, seed: int) -> tuple[dict, list]:
    rng = np.random.default_rng(seed)
    images, gts, dts = [], [], []
    aid = 1
    for i in range(n_images):
        images.append({"id": i + 1, "file_name": f"frame_{i:05d}.png", "width": 640, "height": 480})
        boxes = []
        for _ in range(rng.poisson(15)):
            w, h = rng.uniform(8, 150, 2)
            x, y = rng.uniform(0, 640 - w), rng.uniform(0, 480 - h)
            gts.append({"id": aid, "image_id": i + 1, "category_id": 1, "bbox": [x, y, w, h], "area": w * h,
                        "iscrowd": 0})
            aid += 1
            boxes.append((x, y, w, h))
        for _ in range(rng.poisson(30)):
            if boxes and rng.random() < 0.5:
                x, y, w, h = boxes[rng.integers(len(boxes))]
                x, y = x + rng.normal(0, w * 0.1), y + rng.normal(0, h * 0.1)
                w, h = w * np.exp(rng.normal(0, 0.1)), h * np.exp(rng.normal(0, 0.1))
            else:
                w, h = rng.uniform(8, 150, 2)
                x, y = rng.uniform(0, 640 - w), rng.uniform(0, 480 - h)
            dts.append({"image_id": i + 1, "category_id": 1, "bbox": [float(x), float(y), float(w), float(h)],
                        "score": float(rng.random())})
    gt = {"images": images, "annotations": gts,
          "categories": [{"id": 1, "name": "apple"}, {"id": 2, "name": "branch"}]}
    return gt, dts


def pycocotools_ap(gt_src, dt_src, *, max_dets: int) -> tuple[dict, float]:
    """Plain pycocotools: COCO + loadRes + COCOeval.evaluate/accumulate; AP read at maxDets=max_dets."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        if isinstance(gt_src, dict):
            g = COCO()
            g.dataset = gt_src
            g.createIndex()
        else:
            g = COCO(str(gt_src))
        d = g.loadRes(dt_src if isinstance(dt_src, list) else str(dt_src))
        ev = COCOeval(g, d, "bbox")
        ev.params.maxDets = det.max_dets_list(max_dets)
        ev.evaluate()
        ev.accumulate()
    elapsed = time.perf_counter() - t0
    p = ev.params
    aps = det.ap_from_precision(ev.eval["precision"], iou_thrs=p.iouThrs, area_labels=p.areaRngLbl,
                                max_dets=p.maxDets, max_det=max_dets)
    return aps, elapsed


def max_diff(a: dict, b: dict) -> float:
    out = 0.0
    for k in AP_KEYS:
        if (a[k] is None) != (b[k] is None):
            return float("inf")
        if a[k] is not None:
            out = max(out, abs(a[k] - b[k]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-dets", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=1, help="take the best of N timings of each")
    args = ap.parse_args()

    gt_dict, dts = make_data(args.images, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        gt_path, res_path = Path(tmp) / "gt.json", Path(tmp) / "results.json"
        gt_path.write_text(json.dumps(gt_dict))
        res_path.write_text(json.dumps(dts))
        gt_ds = load_coco(gt_path)
        pred_ds = results_to_dataset(read_json(res_path), gt=gt_ds, path=res_path)
        n_gt, n_dt = len(gt_dict["annotations"]), len(dts)
        settings = f"images={args.images} gt={n_gt} pred={n_dt} max_dets={args.max_dets} iou=0.5 conf=0.5"

        t_pc = t_core = t_pc_files = t_files = t_ap = float("inf")
        for _ in range(args.repeat):
            # in memory: pycocotools from dicts vs harvest's core on loaded Datasets (all metrics + curves)
            g, d = copy.deepcopy(gt_dict), copy.deepcopy(dts)
            ref, t = pycocotools_ap(g, d, max_dets=args.max_dets)
            t_pc = min(t_pc, t)
            t0 = time.perf_counter()
            ev = evaluate_detection(gt_ds, pred_ds, max_dets=args.max_dets)
            t_core = min(t_core, time.perf_counter() - t0)
            t0 = time.perf_counter()
            with det.gc_paused():
                det.coco_ap(gt_ds, pred_ds, max_dets=args.max_dets)
            t_ap = min(t_ap, time.perf_counter() - t0)
            # from files: COCO(file)+loadRes(file) vs `harvest evaluate`'s core (load_coco with validation + all)
            ref_f, t = pycocotools_ap(gt_path, res_path, max_dets=args.max_dets)
            t_pc_files = min(t_pc_files, t)
            t0 = time.perf_counter()
            ev_f = evaluate(res_path, gt_path=gt_path, max_dets=args.max_dets)
            t_files = min(t_files, time.perf_counter() - t0)

    print(f"eval_bench: {settings}")
    print(f"core (in memory): pycocotools COCOeval {t_pc:.3f} s, harvest evaluate_detection {t_core:.3f} s "
          f"(AP + per-image/pooled F1 + IoU + F1-vs-conf curve), speed-up {t_pc / t_core:.2f}x (target >= 5x)")
    print(f"of which AP alone (faster-coco-eval on harvest's records) {t_ap:.3f} s: {t_pc / t_ap:.2f}x pycocotools")
    print(f"from files: pycocotools COCO+loadRes+COCOeval {t_pc_files:.3f} s, harvest evaluate() {t_files:.3f} s, "
          f"speed-up {t_pc_files / t_files:.2f}x")
    d1, d2 = max_diff(ev.metrics, ref), max_diff(ev_f.metrics, ref_f)
    print(f"max |AP difference| over {', '.join(AP_KEYS)}: {max(d1, d2):.3g} (target <= 1e-9)")
    print("AP: " + ", ".join(f"{k}={ev.metrics[k]:.6f}" for k in AP_KEYS)
          + f"; f1={ev.metrics['f1']:.4f} f1_pooled={ev.metrics['f1_pooled']:.4f} iou_box={ev.metrics['iou_box']:.4f}")
    return 0 if max(d1, d2) <= 1e-9 else 1


if __name__ == "__main__":
    raise SystemExit(main())
