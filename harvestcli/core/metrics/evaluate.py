"""`harvest evaluate`'s core: load and align predictions with the ground truth, then compute one task's metrics.

Images are matched by `file_name` for dataset-form predictions (exactly, else by unique path suffix:
`000000.png` ↔ `color/000000.png`, see `keys.align_keys`) and by `image_id` for a COCO results list. A GT
image missing from the predictions counts as all missed (the count is noted, `n_gt_images_unpredicted`) unless
`only_predicted` scores just the GT images the predictions hold; a prediction image missing from the GT is an
InputError unless `ignore_extra`. Predictions that hold no score below the evaluation conf (cut at detect's
default) are noted too: their AP and PR curve are those of the cut.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.io.formats.coco import dataset_from_dict, load_coco, read_json, results_to_dataset
from harvestcli.core.metrics import detection as det
from harvestcli.core.metrics.bins import BY_ATTRIBUTE, BY_BINS, bin_of
from harvestcli.core.progress import ProgressFn
from harvestcli.core.records import Annotation, Dataset

TASKS = ("detect", "segment", "semantic", "fruits")
BY_CHOICES = ("distance", "occlusion", "size")


@dataclass
class Evaluation:
    """What `evaluate` computed: flat metrics (SPEC §2 keys + settings), per-image rows, the `--by` table."""

    task: str
    metrics: dict[str, Any]
    per_image: list[dict[str, Any]]
    by: str | None = None
    by_rows: list[dict[str, Any]] = field(default_factory=list)
    curves: det.ConfCurves | None = None
    category_names: dict[int, str] = field(default_factory=dict)
    operating_points: dict[int, tuple[float, float]] = field(default_factory=dict)  # category → (recall, precision)
    notes: list[str] = field(default_factory=list)  # what makes the figures differ from a plain reading


@dataclass
class AlignedPredictions:
    dataset: Dataset  # annotations use GT image ids
    index: dict[str, int]  # GT file_name → index in dataset.images (dataset-form predictions only)
    form: str  # "dataset" or "results"
    n_extra_ignored: int = 0


# -- loading ------------------------------------------------------------------------------------------------------

def _check_unique_file_names(ds: Dataset, path: Path) -> None:
    seen: dict[str, int] = {}
    for i, im in enumerate(ds.images):
        if im.file_name in seen:
            raise InputError(path, f"images[{i}]: duplicate file_name {im.file_name!r} (also images[{seen[im.file_name]}])")
        seen[im.file_name] = i


def load_predictions(path: Path, *, gt: Dataset, gt_path: Path, ignore_extra: bool = False,
                     need_masks: bool = False) -> AlignedPredictions:
    """Dataset-form predictions (images matched by file_name) or a COCO results list (by image_id)."""
    data = read_json(path)
    gt_cats = {c["id"] for c in gt.categories}
    if isinstance(data, list):
        ds = results_to_dataset(data, gt=gt, path=path, ignore_extra=ignore_extra)
        gt_ids = {im.id for im in gt.images}
        n_extra = len({str(r.get("image_id")) for r in data if isinstance(r, dict) and r.get("image_id") not in gt_ids})
        if need_masks:
            for i, r in enumerate(data):
                if r.get("image_id") in gt_ids and not r.get("segmentation"):
                    raise InputError(path, f"[{i}]: prediction has no 'segmentation' mask (needed by --task segment)")
        return AlignedPredictions(dataset=ds, index={}, form="results", n_extra_ignored=n_extra)
    pred = dataset_from_dict(data, path=path)
    _check_unique_file_names(pred, path)
    gt_by_name = gt.image_by_file_name()
    from harvestcli.core.metrics.keys import align_keys

    name_map = align_keys([im.file_name for im in pred.images], gt_by_name, pred_path=path, gt_path=gt_path)
    id_map: dict[int, int] = {}
    images = []
    n_extra = 0
    for i, im in enumerate(pred.images):
        g = gt_by_name.get(name_map.get(im.file_name, ""))
        if g is None:
            if ignore_extra:
                n_extra += 1
                continue
            raise InputError(path, f"images[{i}]: file_name {im.file_name!r} is not in the ground truth {gt_path} "
                             "(use --ignore-extra to skip it)")
        if (im.width, im.height) != (g.width, g.height):
            raise InputError(path, f"images[{i}]: {im.file_name!r} is {im.width}x{im.height} but "
                             f"{g.width}x{g.height} in the ground truth")
        id_map[im.id] = g.id
        images.append(dataclasses.replace(im, id=g.id))
    anns = []
    for j, a in enumerate(pred.annotations):
        if a.image_id not in id_map:
            continue  # an ignored extra image
        if a.category_id not in gt_cats:
            raise InputError(path, f"annotations[{j}]: category_id {a.category_id} is not among the ground truth's "
                             f"categories {sorted(gt_cats)}")
        if a.score is None:
            raise InputError(path, f"annotations[{j}]: prediction has no 'score'")
        if need_masks and a.rle is None:
            raise InputError(path, f"annotations[{j}]: prediction has no 'segmentation' mask (needed by --task segment)")
        anns.append(dataclasses.replace(a, image_id=id_map[a.image_id]))
    ds = Dataset(images=images, annotations=anns, categories=list(gt.categories), info=pred.info, root=pred.root)
    return AlignedPredictions(dataset=ds, index={name_map[im.file_name]: k for k, im in enumerate(images)}, form="dataset",
                              n_extra_ignored=n_extra)


def _require_masks(ds: Dataset, path: Path) -> None:
    for j, a in enumerate(ds.annotations):
        if a.rle is None:
            raise InputError(path, f"annotations[{j}]: no 'segmentation' mask (needed by --task segment)")


# -- detect / segment ---------------------------------------------------------------------------------------------

def _gt_area(a: Annotation) -> float:
    if "area" in a.extra:
        return float(a.extra["area"])
    if a.rle is not None:
        from harvestcli.core.io.formats.coco import rle_area

        return rle_area(a.rle)
    return a.bbox_xywh[2] * a.bbox_xywh[3]


def _attr(a: Annotation, by: str, *, ground_truth: bool) -> float | None:
    if by == "size":
        return _gt_area(a) if ground_truth else a.bbox_xywh[2] * a.bbox_xywh[3]
    v = a.extra.get(BY_ATTRIBUTE[by])
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        return float(v)
    return None


def _by_table(matches: list[det.ImageMatches], *, by: str, conf_thr: float, gt: Dataset, gt_path: Path,
              mask_pairs: dict[tuple[int, int], float] | None) -> list[dict[str, Any]]:
    """Pooled P/R/F1 and IoU per bin of a GT attribute. A matched prediction belongs to its GT's bin; an
    unmatched one to the bin of its own attribute (its box area for size, its own `distance_m`/`occlusion`
    if it has one). Where some false positives carry no attribute, precision and F1 are left undefined."""
    bins = BY_BINS[by]
    gt_index = {id(a): k for k, a in enumerate(gt.annotations)}
    stats = {label: {"n_gt": 0, "tp": 0, "fp": 0, "iou": 0.0, "miou": 0.0} for label, _, _ in bins}
    unassigned_fp = 0
    for m in matches:
        gt_bins = []
        for a in m.gt:
            v = _attr(a, by, ground_truth=True)
            if v is None:
                raise InputError(gt_path, f"annotations[{gt_index[id(a)]}]: no '{BY_ATTRIBUTE[by]}' "
                                 f"(needed by --by {by})")
            b = bin_of(v, bins)
            gt_bins.append(b)
            if b is not None:
                stats[b]["n_gt"] += 1
        keep = (m.scores >= conf_thr) & ~m.ignored
        for i in np.flatnonzero(keep):
            if m.tp[i]:
                b = gt_bins[m.match_gt[i]]
                if b is not None:
                    stats[b]["tp"] += 1
                    stats[b]["iou"] += float(m.match_iou[i])
                    if mask_pairs is not None:
                        stats[b]["miou"] += mask_pairs[(m.image_id, int(i))]
            else:
                v = _attr(m.pred[i], by, ground_truth=False)
                b = bin_of(v, bins) if v is not None else None
                if b is None:
                    unassigned_fp += 1
                else:
                    stats[b]["fp"] += 1
    rows = []
    for label, _, _ in bins:
        s = stats[label]
        if s["n_gt"] == 0 and s["fp"] == 0:
            continue
        tp, fp, n_gt = s["tp"], s["fp"], s["n_gt"]
        p, r, f = det.prf(tp, tp + fp, n_gt)
        if unassigned_fp:
            p = f = None
        row = {"bin": label, "n_gt": n_gt, "tp": tp, "fp": fp if not unassigned_fp else None, "fn": n_gt - tp,
               "precision": p, "recall": r, "f1": f, "iou_box": s["iou"] / tp if tp else None}
        if mask_pairs is not None:
            row["iou_mask"] = s["miou"] / tp if tp else None
        rows.append(row)
    if unassigned_fp:
        rows.append({"bin": "unassigned", "n_gt": 0, "tp": 0, "fp": unassigned_fp, "fn": 0, "precision": None,
                     "recall": None, "f1": None, "iou_box": None})
    return rows


def evaluate_detection(gt: Dataset, pred: Dataset, *, task: str = "detect", iou_thr: float = 0.5,
                       conf_thr: float = 0.5, max_dets: int = 300, by: str | None = None,
                       gt_path: Path | None = None, curves: bool = True,
                       progress: ProgressFn | None = None) -> Evaluation:
    """Box (and, for `segment`, mask) metrics of `pred` (GT image ids) against `gt`. `progress` wraps the
    per-image loops (see `core.progress`)."""
    with det.gc_paused():
        return _evaluate_detection(gt, pred, task=task, iou_thr=iou_thr, conf_thr=conf_thr, max_dets=max_dets,
                                   by=by, gt_path=gt_path, curves=curves, progress=progress)


def _evaluate_detection(gt: Dataset, pred: Dataset, *, task: str, iou_thr: float, conf_thr: float, max_dets: int,
                        by: str | None, gt_path: Path | None, curves: bool,
                        progress: ProgressFn | None) -> Evaluation:
    segment = task == "segment"
    matches = det.match_images(gt, pred, iou_thr=iou_thr, progress=progress)
    rows = det.counts_at(matches, conf_thr=conf_thr)
    metrics: dict[str, Any] = {}
    metrics.update(det.summarise_counts(rows))
    mask_pairs: dict[tuple[int, int], float] | None = None
    if segment:
        mask_pairs = {}
        pair_ious = det.mask_pair_ious(matches, conf_thr=conf_thr, progress=progress)
        for m, r, (idx, ious) in zip(matches, rows, pair_ious):
            mask_pairs.update({(m.image_id, int(i)): float(v) for i, v in zip(idx, ious)})
            r.mask_iou_sum, r.mask_iou_n = float(ious.sum()), len(idx)
        n = sum(len(idx) for idx, _ in pair_ious)
        metrics["iou_mask"] = float(sum(ious.sum() for _, ious in pair_ious) / n) if n else None
    metrics.update(det.coco_ap(gt, pred, max_dets=max_dets, masks=segment))
    ev = Evaluation(task=task, metrics=metrics, per_image=[], by=by,
                    category_names={int(c["id"]): str(c.get("name", c["id"])) for c in gt.categories})
    ev.operating_points = det.operating_points(matches, conf_thr=conf_thr)
    if curves:
        ev.curves = det.conf_curves(matches)
        metrics["best_conf"] = ev.curves.best_conf
        metrics["best_f1"] = ev.curves.best_f1
    for r in rows:
        row = {"file_name": r.file_name, "image_id": r.image_id, "n_gt": r.n_gt, "n_pred": r.n_pred, "tp": r.tp,
               "fp": r.fp, "fn": r.fn, "precision": r.precision, "recall": r.recall, "f1": r.f1,
               "iou_box": r.iou_sum / r.tp if r.tp else None}
        if segment:
            row["iou_mask"] = r.mask_iou_sum / r.mask_iou_n if r.mask_iou_n else None
        ev.per_image.append(row)
    if by is not None:
        ev.by_rows = _by_table(matches, by=by, conf_thr=conf_thr, gt=gt, gt_path=gt_path or Path("ground truth"),
                               mask_pairs=mask_pairs)
        for row in ev.by_rows:
            if row["bin"] == "unassigned":
                continue
            for k in ("n_gt", "precision", "recall", "f1", "iou_box", "iou_mask"):
                if k in row:
                    metrics[f"{k}_{row['bin']}"] = row[k]
    metrics.update({"n_images": len(gt.images), "n_pred": len(pred.annotations)})
    return ev


# -- the entry point ----------------------------------------------------------------------------------------------

def evaluate(pred_path: Path, *, gt_path: Path, task: str = "detect", iou_thr: float = 0.5, conf_thr: float = 0.5,
             max_dets: int = 300, by: str | None = None, ignore_extra: bool = False, only_predicted: bool = False,
             progress: ProgressFn | None = None) -> Evaluation:
    """Load both files, check them, and compute `task`'s metrics; settings are added to the metrics.
    `progress(items, total, stage)` wraps the per-image (fruits: per-frame) loops so that a caller can show
    progress (see `core.progress`); COCO AP is one pycocotools call and is not tracked."""
    with det.gc_paused():
        return _evaluate(Path(pred_path), gt_path=Path(gt_path), task=task, iou_thr=iou_thr, conf_thr=conf_thr,
                         max_dets=max_dets, by=by, ignore_extra=ignore_extra, only_predicted=only_predicted,
                         progress=progress)


def _predicted_only(gt: Dataset, aligned: AlignedPredictions) -> Dataset:
    """`gt` cut to the images the predictions hold (dataset form: their image entries; a results list: the images
    with at least one result)."""
    keep = {im.id for im in aligned.dataset.images} if aligned.form == "dataset" else \
        {a.image_id for a in aligned.dataset.annotations}
    return Dataset(images=[im for im in gt.images if im.id in keep],
                   annotations=[a for a in gt.annotations if a.image_id in keep], categories=list(gt.categories),
                   info=gt.info, root=gt.root)


def _coverage(gt: Dataset, aligned: AlignedPredictions, *, only_predicted: bool) -> tuple[Dataset, dict[str, Any],
                                                                                          list[str]]:
    """(the GT to score, counts for metrics.json, notes): GT images without an entry in dataset-form predictions
    count as all missed unless `only_predicted` leaves them out (a results list lists no images, so without
    `only_predicted` nothing can be said)."""
    counts: dict[str, Any] = {}
    notes: list[str] = []
    if aligned.form == "dataset":
        predicted = {im.id for im in aligned.dataset.images}
        n = sum(im.id not in predicted for im in gt.images)
        counts["n_gt_images_unpredicted"] = n
        if n and not only_predicted:
            notes.append(f"{n} GT images have no predictions and count as all missed "
                         "(--only-predicted scores only the predicted ones)")
    if only_predicted:
        scored = _predicted_only(gt, aligned)
        if aligned.form == "results":  # its images are GT's: keep the scored ones
            kept = {im.id for im in scored.images}
            d = aligned.dataset
            aligned.dataset = Dataset(images=[im for im in d.images if im.id in kept], annotations=d.annotations,
                                      categories=d.categories, info=d.info, root=d.root)
        counts["n_gt_images_left_out"] = len(gt.images) - len(scored.images)
        if counts["n_gt_images_left_out"]:
            notes.append(f"--only-predicted: scored {len(scored.images)} of {len(gt.images)} GT images (those with "
                         "predictions)")
        gt = scored
    counts["only_predicted"] = only_predicted
    return gt, counts, notes


def _cut_note(pred: Dataset, *, conf_thr: float) -> tuple[dict[str, Any], list[str]]:
    """When no prediction scores below the evaluation conf, AP and the PR curve see only the predictions above a
    cut (detect's default --conf 0.5), not the whole curve: say so, with the lowest score."""
    scores = [float(a.score) for a in pred.annotations if a.score is not None]
    if not scores:
        return {}, []
    low = min(scores)
    cut = conf_thr > 0 and low >= conf_thr
    out: dict[str, Any] = {"pred_min_score": round(low, 5), "pred_cut_at_conf": cut}
    if not cut:
        return out, []
    return out, [f"no prediction scores below --conf {conf_thr:g}: AP and the PR curve are computed from predictions "
                 f"cut at {low:.3g}; re-run detect/segment with --val (conf 0.001) for the full curve"]


def _evaluate(pred_path: Path, *, gt_path: Path, task: str, iou_thr: float, conf_thr: float, max_dets: int,
              by: str | None, ignore_extra: bool, only_predicted: bool, progress: ProgressFn | None) -> Evaluation:
    if task not in TASKS:
        raise UsageError(f"--task must be one of {', '.join(TASKS)}, got {task!r}")
    if by is not None and by not in BY_CHOICES:
        raise UsageError(f"--by must be one of {', '.join(BY_CHOICES)}, got {by!r}")
    if not 0.0 < iou_thr <= 1.0:
        raise UsageError(f"--iou must lie in (0, 1], got {iou_thr}")
    if not 0.0 <= conf_thr <= 1.0:
        raise UsageError(f"--conf must lie in [0, 1], got {conf_thr}")
    if max_dets < 1:
        raise UsageError(f"--max-dets must be >= 1, got {max_dets}")
    settings = {"task": task, "iou_thr": iou_thr, "conf_thr": conf_thr, "max_dets": max_dets, "by": by,
                "pred": str(pred_path), "gt": str(gt_path)}
    if task == "fruits" and only_predicted:
        raise UsageError("--only-predicted applies to images (detect, segment, semantic), not to fruits")

    if task == "fruits":
        from harvestcli.core.metrics.fruits import evaluate_fruits, parse_fruits

        if by == "size":
            raise UsageError("--by size applies to boxes (detect, segment); fruits split by distance or occlusion")
        gt_frames = parse_fruits(read_json(gt_path), path=gt_path)
        pred_frames = parse_fruits(read_json(pred_path), path=pred_path)
        res = evaluate_fruits(gt_frames, pred_frames, pred_path=pred_path, ignore_extra=ignore_extra, by=by,
                              gt_path=gt_path, progress=progress)
        return Evaluation(task=task, metrics={**res.metrics, **settings}, per_image=res.per_frame, by=by,
                          by_rows=res.by_rows)

    gt = load_coco(gt_path)
    _check_unique_file_names(gt, gt_path)
    if task == "segment":
        _require_masks(gt, gt_path)
    aligned = load_predictions(pred_path, gt=gt, gt_path=gt_path, ignore_extra=ignore_extra,
                               need_masks=task == "segment")
    gt, coverage, notes = _coverage(gt, aligned, only_predicted=only_predicted)
    counts = {"n_images_extra_ignored": aligned.n_extra_ignored, **coverage}

    if task == "semantic":
        from harvestcli.core.metrics.semantic import evaluate_semantic

        if by is not None:
            raise UsageError("--by splits objects by a ground-truth attribute; --task semantic scores pixels")
        if aligned.form == "results":
            raise InputError(pred_path, "a COCO results list holds no semantic masks; --task semantic needs a "
                             "predictions file whose images carry 'semantic_file'")
        res = evaluate_semantic(gt, aligned.dataset, gt_path=gt_path, pred_path=pred_path, pred_index=aligned.index,
                                progress=progress)
        return Evaluation(task=task, metrics={**res.metrics, "n_images": len(gt.images), **counts, **settings},
                          per_image=res.per_image, notes=notes)

    ev = evaluate_detection(gt, aligned.dataset, task=task, iou_thr=iou_thr, conf_thr=conf_thr, max_dets=max_dets,
                            by=by, gt_path=gt_path, progress=progress)
    cut, cut_notes = _cut_note(aligned.dataset, conf_thr=conf_thr)
    ev.metrics.update(counts)
    ev.metrics.update(cut)
    ev.metrics.update(settings)
    ev.notes = notes + cut_notes
    return ev
