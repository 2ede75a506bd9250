"""`harvest evaluate`'s run: score predictions (evaluate.py) and write OUT/metrics.json, OUT/per_image.csv,
OUT/args.yaml and, where the task has confidence curves, OUT/pr_curve.png and OUT/f1_conf.png. The command
claims OUT, calls `run_evaluate` and renders the Evaluation it returns."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from harvestcli.core.metrics.evaluate import Evaluation
from harvestcli.core.progress import ProgressFn


def per_image_csv(rows: list[dict[str, Any]]) -> str:
    """per_image.csv's text: the columns of every row in first-seen order, None as an empty cell."""
    buf = io.StringIO()
    if rows:
        fields = list(rows[0].keys())
        for r in rows[1:]:
            fields += [k for k in r if k not in fields]
        writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    return buf.getvalue()


def run_evaluate(pred: Path, *, gt: Path, out: Path, task: str = "detect", iou: float = 0.5, conf: float = 0.5,
                 max_dets: int = 300, by: str | None = None, ignore_extra: bool = False, only_predicted: bool = False,
                 progress: ProgressFn | None = None) -> Evaluation:
    """Score `pred` against `gt` (see evaluate.evaluate) and write the results into `out`, which the command has
    claimed. `progress` wraps the per-image (fruits: per-frame) loops."""
    from harvestcli.core.atomic import write_json, write_text, write_yaml
    from harvestcli.core.metrics.evaluate import evaluate

    ev = evaluate(pred, gt_path=gt, task=task, iou_thr=iou, conf_thr=conf, max_dets=max_dets, by=by,
                  ignore_extra=ignore_extra, only_predicted=only_predicted, progress=progress)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_yaml(out / "args.yaml", {"command": "evaluate", "pred": str(pred), "gt": str(gt), "task": task,
                                   "iou": iou, "conf": conf, "max_dets": max_dets, "by": by,
                                   "ignore_extra": ignore_extra, "only_predicted": only_predicted,
                                   "out": str(out)})
    write_json(out / "metrics.json", ev.metrics, indent=2)
    write_text(out / "per_image.csv", per_image_csv(ev.per_image))
    if ev.curves is not None:
        from harvestcli.core.io.images import write_image
        from harvestcli.core.metrics.plots import f1_conf_image, pr_curve_image

        write_image(out / "pr_curve.png", pr_curve_image(
            ev.curves, category_names=ev.category_names, iou_thr=iou, ap50=ev.metrics.get("ap50"), conf_thr=conf,
            operating_points=ev.operating_points))
        write_image(out / "f1_conf.png", f1_conf_image(ev.curves, conf_thr=conf))
    return ev
