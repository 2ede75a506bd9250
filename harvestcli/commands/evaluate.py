"""`harvest evaluate PRED --gt GT --out DIR`: the thesis's metrics, with AP equal to pycocotools.

Writes DIR/metrics.json (flat keys, SPEC §2, plus the settings used), DIR/per_image.csv (one row per GT image,
or per frame for fruits), DIR/args.yaml and, for detect/segment, DIR/pr_curve.png and DIR/f1_conf.png.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import JsonFlag, NoProgress, OutDir, Overwrite, finite, positive

app = typer.Typer()


class Task(str, Enum):
    detect = "detect"
    segment = "segment"
    semantic = "semantic"
    fruits = "fruits"


class By(str, Enum):
    distance = "distance"
    occlusion = "occlusion"
    size = "size"

_DETECT_ROWS = (
    ("f1", "F1 (per-image mean)"), ("precision", "precision (per-image mean)"), ("recall", "recall (per-image mean)"),
    ("f1_pooled", "F1 pooled"), ("precision_pooled", "precision pooled"), ("recall_pooled", "recall pooled"),
    ("iou_box", "box IoU (matched)"), ("iou_mask", "mask IoU (matched)"),
    ("ap50", "AP50"), ("ap", "AP 50:95"), ("ap75", "AP75"), ("ap_small", "AP small"), ("ap_medium", "AP medium"),
    ("ap_large", "AP large"), ("ap50_mask", "mask AP50"), ("ap_mask", "mask AP 50:95"), ("ap75_mask", "mask AP75"),
    ("best_conf", "best conf (max F1)"), ("best_f1", "F1 at best conf"),
    ("tp", "TP"), ("fp", "FP"), ("fn", "FN"), ("n_images", "images"), ("n_gt", "GT objects"),
    ("n_pred", "predictions"), ("n_pred_conf", "predictions >= conf"),
)
_SEMANTIC_ROWS = (
    ("iou_apple", "IoU apple"), ("iou_branch", "IoU branch"), ("iou_background", "IoU background"),
    ("miou", "mean IoU"), ("pixel_acc", "pixel accuracy"), ("n_images", "images"),
)
_FRUIT_ROWS = (
    ("n_fruits", "GT fruits"), ("n_matched", "matched"), ("centre_acc_5cm", "centre acc (5 cm)"),
    ("orient_acc_10deg", "orientation acc (10°)"), ("centre_err_mean_m", "centre error mean (m)"),
    ("centre_err_sd_m", "centre error SD (m)"), ("radius_err_mean_m", "radius error mean (m)"),
    ("radius_err_sd_m", "radius error SD (m)"), ("orient_err_mean_deg", "orientation error mean (°)"),
    ("orient_err_sd_deg", "orientation error SD (°)"),
    ("n_fruits_in_cone", "GT axis within 60° of +z"), ("orient_acc_10deg_in_cone", "  orientation acc (10°)"),
    ("orient_err_mean_deg_in_cone", "  orientation error mean (°)"),
    ("orient_err_sd_deg_in_cone", "  orientation error SD (°)"),
)


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4f}" if abs(value) < 1 else f"{value:.3f}"
    return str(value)


def _render(ev: Any, out: Path) -> None:
    from rich.table import Table

    console = stdout_console()
    m = ev.metrics
    if ev.task in ("detect", "segment"):
        title = (f"harvest evaluate · {ev.task} · IoU ≥ {m['iou_thr']:g}, conf ≥ {m['conf_thr']:g}, "
                 f"max_dets {m['max_dets']}")
    elif ev.task == "fruits":
        title = "harvest evaluate · fruits · centre ≤ 5 cm, orientation ≤ 10°, by GT distance"
    else:
        title = "harvest evaluate · semantic · pixel IoU over all images"
    if ev.task == "fruits":
        from harvestcli.core.metrics.bins import DISTANCE_BINS

        bins = [label for label, _, _ in DISTANCE_BINS if f"n_fruits_{label}" in m]
        table = Table(title=title)
        table.add_column("metric")
        for col in ["all", *bins]:
            table.add_column(col, justify="right")
        for key, label in _FRUIT_ROWS:
            table.add_row(label, _fmt(m.get(key)), *[_fmt(m.get(f"{key}_{b}")) for b in bins])
    else:
        rows = _SEMANTIC_ROWS if ev.task == "semantic" else _DETECT_ROWS
        table = Table(title=title)
        table.add_column("metric")
        table.add_column("value", justify="right")
        for key, label in rows:
            if key in m:
                table.add_row(label, _fmt(m[key]))
    console.print(table)
    if ev.by_rows and ev.task == "fruits":
        by_table = Table(title=f"fruits by {ev.by}")
        by_table.add_column("metric")
        for r in ev.by_rows:
            by_table.add_column(str(r["bin"]), justify="right")
        for key, label in _FRUIT_ROWS:
            by_table.add_row(label, *[_fmt(r.get(key)) for r in ev.by_rows])
        console.print(by_table)
    elif ev.by_rows:
        cols = list(ev.by_rows[0].keys())
        for r in ev.by_rows[1:]:
            cols += [k for k in r if k not in cols]
        by_table = Table(title=f"by {ev.by}")
        for c in cols:
            by_table.add_column(c, justify="left" if c == "bin" else "right")
        for r in ev.by_rows:
            by_table.add_row(*[_fmt(r.get(c)) for c in cols])
        console.print(by_table)
    console.print(f"wrote {out / 'metrics.json'}, {out / 'per_image.csv'}"
                  + (f", {out / 'pr_curve.png'}, {out / 'f1_conf.png'}" if ev.curves is not None else ""))


@app.command("evaluate")
def evaluate(
    pred: Annotated[Path, typer.Argument(help="Predictions: dataset-form COCO JSON, a COCO results list, or "
                                         "fruits.json (--task fruits).", show_default=False)],
    gt: Annotated[Path, typer.Option("--gt", help="Ground truth: COCO JSON (--task fruits: fruits.json or synth's "
                                     "fruits_gt.json).", show_default=False)],
    out: OutDir,
    task: Annotated[Task, typer.Option("--task", help="What to score: boxes, boxes + masks, semantic PNGs or "
                                       "fruit models.")] = Task.detect,
    iou: Annotated[float, typer.Option("--iou", max=1.0, callback=positive, help="Box IoU a prediction needs with an unmatched GT box to be a "
                                       "true positive.")] = 0.5,
    conf: Annotated[float, typer.Option("--conf", min=0.0, max=1.0, callback=finite, help="Score a prediction needs to count for P/R/F1 and IoU.")] = 0.5,
    max_dets: Annotated[int, typer.Option("--max-dets", min=1, max=100000, help="Detections per image kept for AP (COCO maxDets; AP "
                                          "is read at this value).")] = 300,
    by: Annotated[Optional[By], typer.Option("--by", help="Also split the metrics by a GT attribute: distance "
                                              "(annotation distance_m), occlusion (annotation occlusion) or size "
                                              "(COCO box area small/medium/large).")] = None,
    ignore_extra: Annotated[bool, typer.Option("--ignore-extra", help="Skip prediction images (frames) that are not "
                                               "in the ground truth instead of failing.")] = False,
    only_predicted: Annotated[bool, typer.Option("--only-predicted", help="Score only the ground-truth images the "
                                                 "predictions hold (a results list: those with a result), e.g. a "
                                                 "few labelled photos against a larger GT; by default a GT image "
                                                 "without predictions counts as all missed.")] = False,
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Score predictions against ground truth: per-image and pooled P/R/F1, box/mask IoU, COCO AP (equal to
    pycocotools at --max-dets), semantic IoU, or fruit centre/orientation accuracy by distance.

    Example: harvest evaluate runs/detect/predictions.json --gt data/val/annotations.json --out runs/eval
    """
    from harvestcli.core.metrics.run import run_evaluate
    from harvestcli.core.paths import claim_output_dir

    claim_output_dir(out, "evaluate", overwrite=overwrite)  # a wrong-kind or used output fails now, not after scoring
    task_name = task.value
    # one display per per-image (fruits: per-frame) loop
    wrap = progress_fn("evaluate", enabled=not no_progress, unit="frames" if task_name == "fruits" else "images",
                       stages=True)
    out = Path(out)
    ev = run_evaluate(pred, gt=gt, out=out, task=task_name, iou=iou, conf=conf, max_dets=max_dets,
                      by=by.value if by is not None else None, ignore_extra=ignore_extra,
                      only_predicted=only_predicted, progress=wrap)
    if ev.notes:
        from rich.markup import escape

        from harvestcli.commands._console import stderr_console

        err = stderr_console()
        for note in ev.notes:  # one line each: what makes the figures differ from a plain reading
            err.print(f"[yellow]note:[/yellow] {escape(note)}")
    if json_out:
        print_json_line({"out": str(out), **ev.metrics})
    else:
        _render(ev, out)
