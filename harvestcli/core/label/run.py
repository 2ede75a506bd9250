"""`harvest label`'s run: one SOURCE labelled into DIR/labels.json, DIR/review.csv and DIR/args.yaml (and
DIR/FORMAT/, DIR/overlays/). The command parses and checks its options, calls `run_label`, and renders the
`LabelSummary` it returns (its `as_dict()` is the `--json` line).

`--method model` labels with a harvest network (model_labeller.py; `--fit` fine-tunes it first, fit_model.py);
`--method crcnn` with the thesis's classical labeller (pipeline.py, over processes by parallel.py). Either way the
labels are checkpointed every CHECKPOINT_EVERY frames, so `--resume` continues a run that was stopped.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harvestcli.core.progress import ProgressFn

CHECKPOINT_EVERY = 50  # frames between intermediate writes of labels.json (what --resume picks up)
CRCNN_MARGIN = 0.1  # crcnn: NCC scores within this of the threshold count as near it (review.csv)


@dataclass(frozen=True)
class LabelConfig:
    """The labelling settings, checked by the command: `method` is 'model' or 'crcnn', `fmt` one of the label
    formats, `workers` >= 1."""

    method: str
    fmt: str = "coco"
    fit_seed: Path | None = None  # --fit: a COCO file of a few boxed seed images
    model: Path | None = None  # a checkpoint or an earlier --fit's folder; None: the bundled model
    use_filter: bool = True  # crcnn: the CNN ROI head (--no-filter: off)
    conf: float | None = None  # None: the threshold chosen when the model was fitted
    epochs: int | None = None  # --fit --method model
    fit_imgsz: int | None = None  # --fit --method model (None: 320)
    workers: int = 1
    overlays: bool = False


@dataclass(frozen=True)
class FitDone:
    """What `--fit` learnt, told to `on_fit` before the labelling starts."""

    images: int
    boxes: int
    seconds: float
    weights: Any  # where the fitted labeller was saved
    threshold: float
    cv_f1: float | None = None  # --method model: the kept weights' per-image F1 on the held-out seed folds
    kept: str = ""  # --method model: which weights the labeller kept (start or fine-tuned) and why


@dataclass(frozen=True)
class LabelSummary:
    """A label run's result; `as_dict()` is the command's `--json` summary, key for key."""

    command: str
    labels: str
    model: str
    images: int
    skipped: int
    annotations: int
    total_images: int
    total_annotations: int
    method: str
    review: str
    threshold_from: str
    filter: bool
    conf: float
    format: str
    fit_s: float
    seconds: float
    s_per_image: float | None
    workers: int
    overlays: str | None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def check_inputs(config: LabelConfig, out: Path, *, resume: bool, overwrite: bool) -> Path:
    """The checks that must pass before DIR is claimed, then the claim: a bad seed or --model, or a wrong-kind
    output fails now, not after labelling every frame, and leaves no empty DIR behind. Returns DIR."""
    from harvestcli.core.errors import UsageError
    from harvestcli.core.paths import check_output_dir, claim_output_dir

    if config.method == "model":
        from harvestcli.core.label.model_labeller import check_model

        check_model(config.model)
        if config.fit_seed is not None:
            from harvestcli.core.label.fit_model import load_seed

            load_seed(config.fit_seed)
    check_output_dir(out)
    if config.fmt != "coco":
        check_output_dir(out / config.fmt)
    if config.overlays:
        check_output_dir(out / "overlays")
    model = config.model
    if overwrite and model is not None and Path(out).resolve() in (m := Path(model).resolve(), *m.parents):
        raise UsageError(f"--overwrite would remove --model {model} (it is in {out}); choose another --out")
    return claim_output_dir(out, "label", resume=resume, overwrite=overwrite, resumable=True)


def run_label(source: Path, source_options: Any, out: Path, config: LabelConfig, *, resume: bool = False,
              progress: ProgressFn | None = None, fit_progress: Any = False,
              on_fit: Callable[[FitDone], None] | None = None) -> LabelSummary:
    """Label every frame of `source` (read with the core SourceOptions `source_options`) into `out`, which
    `check_inputs` has claimed. `progress` wraps the frame loop (stage 'label'); `fit_progress` is
    fit_model.fit_labeller's `progress` for --fit --method model; `on_fit` is told what --fit learnt."""
    from harvestcli.core.atomic import write_yaml
    from harvestcli.core.io.formats.coco import load_coco, save_coco
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.label import Labeller, default_model_path, fit, load_model, save_model
    from harvestcli.core.label.parallel import label_frames
    from harvestcli.core.label.review import REVIEW_NAME, write_review
    from harvestcli.core.records import CATEGORIES, Annotation, Dataset, ImageEntry

    method, fit_seed, model, conf, workers = config.method, config.fit_seed, config.model, config.conf, config.workers
    src = open_source(source, source_options)
    out.mkdir(parents=True, exist_ok=True)
    t_fit = 0.0
    fit_info = None
    if method == "model":
        from harvestcli.core.label.model_labeller import ModelLabeller

        if fit_seed is not None:
            from harvestcli.core.label.fit_model import ModelFitConfig, fit_labeller

            t0 = time.perf_counter()
            fit_info = fit_labeller(fit_seed, out, init=model, config=ModelFitConfig(
                epochs=config.epochs, imgsz=config.fit_imgsz or 320, threads=workers), progress=fit_progress)
            t_fit = time.perf_counter() - t0
            if on_fit is not None:
                on_fit(FitDone(images=fit_info["seed_images"], boxes=fit_info["seed_boxes"], seconds=t_fit,
                               weights=fit_info["weights"], threshold=fit_info["threshold"],
                               cv_f1=fit_info["cv_start" if fit_info["kept"] == "start" else "cv"]["f1"],
                               kept=fit_info["kept_why"]))
            model = out
        _set_threads(workers)
        from harvestcli.core.many import shared

        mlab = shared(("label-model", str(model), conf), lambda: ModelLabeller.load(model, threshold=conf))
        model_path = mlab.weights
        threshold = mlab.threshold
        labeller = None
    elif fit_seed is not None:
        t0 = time.perf_counter()
        from harvestcli.core.label.fit import FitConfig

        lab_model = fit(fit_seed, config=FitConfig(train_filter=config.use_filter))
        model_path = save_model(lab_model, out)
        t_fit = time.perf_counter() - t0
        if on_fit is not None:
            on_fit(FitDone(images=lab_model.info["seed_images"], boxes=lab_model.info["seed_boxes"], seconds=t_fit,
                           weights=model_path, threshold=lab_model.score_threshold))
    else:
        model_path = Path(model) if model is not None else default_model_path()
        from harvestcli.core.many import shared

        lab_model = shared(("label", str(model_path)), lambda: load_model(model_path))
        model_path = lab_model.path or model_path
    if method == "crcnn":
        labeller = Labeller(lab_model, use_filter=config.use_filter, threads=2)
        threshold = lab_model.score_threshold if conf is None else conf

    labels_path = out / "labels.json"
    images: list[ImageEntry] = []
    annotations: list[Annotation] = []
    done: set[str] = set()
    if resume and labels_path.is_file():
        prev = load_coco(labels_path)
        images, annotations = list(prev.images), list(prev.annotations)
        done = {im.file_name for im in images}
    done_ids = {im.file_name: im.id for im in images}
    next_image = max((im.id for im in images), default=0) + 1
    next_ann = max((a.id for a in annotations), default=0) + 1

    opts = source_options
    args = {  # written with labels.json, so it describes the run that made them (see save)
        "command": "label", "source": str(source), "out": str(out), "fit": str(fit_seed) if fit_seed else None,
        "method": method, "model": str(model_path), "filter": labeller is not None and labeller.use_filter,
        "conf": threshold, "format": config.fmt,
        "resume": resume, "every": opts.every, "start": opts.start_s, "end": opts.end_s, "limit": opts.limit,
        "color_topic": opts.color_topic, "workers": workers, "overlays": config.overlays,
    }
    overlay_dir = out / "overlays" if config.overlays else None
    overlay_names = None
    if overlay_dir is not None:
        from harvestcli.core.names import FrameNames

        overlay_names = FrameNames()

    def draw(frame, boxes_xyxy, scores) -> None:
        """DIR/overlays/NAME.jpg of `frame` with its labels, as `detect --overlays` draws and names them; every
        frame claims its name in source order, done or not, so a resumed run names them as a fresh one would."""
        import numpy as np

        from harvestcli.core.render import draw_detections, write_overlay

        path = overlay_dir / f"{overlay_names.stem(frame.key)}.jpg"
        if boxes_xyxy is not None or not path.is_file():
            if boxes_xyxy is None:  # a frame labelled by the earlier run: its labels from labels.json
                anns = [a for a in annotations if a.image_id == done_ids[frame.key]]
                boxes_xyxy, scores = [a.box_xyxy for a in anns], [a.score or 0.0 for a in anns]
            write_overlay(path, draw_detections(frame.color, np.reshape(np.asarray(boxes_xyxy, float), (-1, 4)),
                                                np.asarray(scores, float)))

    def dataset() -> Dataset:
        return Dataset(images=images, annotations=annotations, categories=[dict(CATEGORIES[0])],
                       info={"description": "harvest label (automatic labels)", "method": method,
                             "labeller": str(model_path), "conf": threshold,
                             "score": "NCC of the template refinement" if method == "crcnn" else
                             "the network's apple confidence"},
                       root=src.image_dir)  # save_coco records it as info.image_root: readers find the images

    def save(ds: Dataset) -> None:
        save_coco(labels_path, ds)
        write_review(out / REVIEW_NAME, review_rows(ds))
        write_yaml(out / "args.yaml", args)

    n_new = n_labels = skipped = 0
    t0 = time.perf_counter()

    def todo():
        nonlocal skipped
        for frame in src.frames():
            if overlay_names is not None:
                overlay_names.stem(frame.key)  # claimed in source order (frames are labelled ahead with --workers)
            if frame.key in done:
                skipped += 1
                if overlay_dir is not None:
                    draw(frame, None, None)
            else:
                yield frame

    if method == "model":
        stream = ((frame, r.labels, r.review) for frame, r in mlab.stream(todo()))
    else:
        stream = _crcnn_stream(label_frames(todo(), labeller=labeller, model_path=Path(model_path),
                                            min_score=threshold - CRCNN_MARGIN, workers=workers),
                               threshold=threshold)
    total = src.count_hint()
    if total is not None:
        total = max(0, total - len(done))
    if progress is not None:
        stream = progress(stream, total, "label")
    for frame, labels, review in stream:
        extra = {}
        if frame.topic:
            extra = {"source": frame.source, "topic": frame.topic, "stamp_ns": frame.stamp_ns}
        extra["review"] = review.to_dict()  # what review.csv ranks by (kept here, so --resume ranks every image)
        entry = ImageEntry(id=next_image, file_name=frame.key, width=frame.width, height=frame.height, extra=extra)
        next_image += 1
        images.append(entry)
        for lab in labels:
            x0, y0, x1, y1 = lab.box_xyxy
            ann_extra = {"source": "auto"}
            if getattr(lab, "fruit_prob", None) is not None:
                ann_extra["fruit_prob"] = round(lab.fruit_prob, 4)
            annotations.append(Annotation(id=next_ann, image_id=entry.id, category_id=1,
                                          bbox_xywh=(round(x0, 2), round(y0, 2), round(x1 - x0, 2), round(y1 - y0, 2)),
                                          score=round(lab.score, 4), rle=getattr(lab, "rle", None),
                                          extra=ann_extra))
            next_ann += 1
            n_labels += 1
        if overlay_dir is not None:
            draw(frame, [lab.box_xyxy for lab in labels], [lab.score for lab in labels])
        n_new += 1
        if n_new % CHECKPOINT_EVERY == 0:
            save(dataset())
    elapsed = time.perf_counter() - t0
    ds = dataset()
    save(ds)
    if config.fmt != "coco":
        from harvestcli.core.io.formats import save_dataset

        # image folders: the images go beside the labels (hard links when possible) so the tool opens them
        save_dataset(ds, out / config.fmt, fmt=config.fmt, images="link" if src.image_dir is not None else "none")
    return LabelSummary(
        command="label", labels=str(labels_path), model=str(model_path), images=n_new, skipped=skipped,
        annotations=n_labels, total_images=len(images), total_annotations=len(annotations), method=method,
        review=str(out / REVIEW_NAME), threshold_from=(
            "--conf" if conf is not None else "fit" if (fit_info or (method == "model" and mlab.sidecar)
                                                        or (method == "crcnn" and fit_seed)) else "default"),
        filter=labeller is not None and labeller.use_filter, conf=threshold, format=config.fmt,
        fit_s=round(t_fit, 2), seconds=round(elapsed, 2), s_per_image=round(elapsed / n_new, 4) if n_new else None,
        workers=workers, overlays=str(overlay_dir) if overlay_dir else None,
    )


def _set_threads(workers: int) -> None:
    """--method model runs the network in this process on `workers` threads."""
    import torch

    torch.set_num_threads(max(1, int(workers)))


def _crcnn_stream(stream, *, threshold: float):
    """(frame, labels >= threshold, review) from crcnn's (frame, labels down to threshold - CRCNN_MARGIN)."""
    import numpy as np

    from harvestcli.core.label.review import review_image

    for frame, labs in stream:
        kept = [lab for lab in labs if lab.score >= threshold]
        review = review_image(boxes=np.array([lab.box_xyxy for lab in labs], float).reshape(-1, 4),
                              scores=np.array([lab.score for lab in labs], float), threshold=threshold,
                              margin=CRCNN_MARGIN,
                              probs=np.array([lab.fruit_prob for lab in kept if lab.fruit_prob is not None], float))
        yield frame, kept, review


def review_rows(ds):
    """(file_name, ImageReview) per image of labels.json, in its order (an entry from a run before review.csv
    existed gets its label count and no doubts)."""
    from harvestcli.core.label.review import ImageReview

    counts: dict[int, int] = {}
    for a in ds.annotations:
        counts[a.image_id] = counts.get(a.image_id, 0) + 1
    rows = []
    for im in ds.images:
        r = im.extra.get("review")
        rows.append((im.file_name, ImageReview.from_dict(r) if isinstance(r, dict) else
                     ImageReview(n_labels=counts.get(im.id, 0), score=None, reasons="labelled without a review")))
    return rows
