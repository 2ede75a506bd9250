"""`harvest label`: automatic apple labels → DIR/labels.json and DIR/review.csv. `--method model` (default): boxes
and masks from a harvest network (core/label/model_labeller.py; `--fit` fine-tunes it, core/label/fit_model.py);
`--method crcnn`: the thesis's C-RCNN labeller (core/label/pipeline.py)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands import _options as opt
from harvestcli.core.cores import DEFAULT_WORKERS

app = typer.Typer()

FORMATS = ("coco", "yolo", "voc", "labelme", "cvat")
METHODS = ("model", "crcnn")
CHECKPOINT_EVERY = 50  # frames between intermediate writes of labels.json (what --resume picks up)


@app.command("label")
@opt.many_sources("label")
def label(
    source: opt.SourceArg,
    out: opt.OutDir,
    method: Annotated[Optional[str], typer.Option("--method", show_default="model", help="model: boxes and masks "
                                                  "from a network (the bundled DaSNet-v2, or --model); crcnn: the "
                                                  "thesis's classical labeller (chosen by itself for --no-filter or "
                                                  "a labeller.npz --model).")] = None,
    fit_seed: Annotated[Optional[Path], typer.Option("--fit", help="Adapt the labeller to this COCO file of a few "
                                                    "images with their apples boxed (masks optional); saves "
                                                    "DIR/labeller.pt (crcnn: DIR/labeller.npz).")] = None,
    model: Annotated[Optional[Path], typer.Option("--model", help="A harvest checkpoint, or the folder of an "
                                                 "earlier --fit (labeller.pt; crcnn: labeller.npz). Default: the "
                                                 "bundled model.")] = None,
    no_filter: Annotated[bool, typer.Option("--no-filter", help="crcnn: skip the CNN ROI head: no fruit check, no box regression (no torch).")] = False,
    conf: Annotated[Optional[float], typer.Option("--conf", min=-1.0, max=1.0, callback=opt.finite, help="Keep labels scoring >= this "
                                                 "(model: a probability in [0, 1]; crcnn: an NCC value in [-1, 1]; "
                                                 "default: the threshold chosen when the model was fitted).")] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", min=1, max=1000, show_default=False,
                                                  help="--fit --method model: training epochs (default: chosen "
                                                       "for the number of seed images).")] = None,
    fit_imgsz: Annotated[Optional[int], typer.Option("--fit-imgsz", min=32, max=2048, callback=opt.stride32,
                                                     show_default=False, help="--fit --method model: training "
                                                     "crop size, a multiple of 32 (default 320).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Also write this format into DIR/FORMAT/ (with the images "
                                     "linked beside it): " + ", ".join(FORMATS) + ".")] = "coco",
    workers: Annotated[Optional[int], typer.Option("--workers", min=1, max=opt.MAX_WORKERS, show_default=DEFAULT_WORKERS,
                                                   help="Label frames on this many processes (one thread each); "
                                                        "the labels are the same as with 1.")] = None,
    overlays: Annotated[bool, typer.Option("--overlays", help="Draw the labels (boxes and scores) into "
                                           "DIR/overlays/*.jpg, named as detect names its overlays.")] = False,
    json_out: opt.JsonFlag = False,
    no_progress: opt.NoProgress = False,
    resume: opt.Resume = False,
    overwrite: opt.Overwrite = False,
    color_topic: opt.ColorTopic = None,
    recursive: opt.Recursive = False,
    every: opt.Every = 1,
    start: opt.Start = None,
    end: opt.End = None,
    limit: opt.Limit = None,
) -> None:
    """Label apples automatically. --method model (default): boxes and instance masks from the bundled
    DaSNet-v2 (or --model), `--fit SEED.json` fine-tunes it on a few labelled images of your orchard first.
    --method crcnn: the thesis's labeller (pixel classes → patches + circle Hough → NCC refinement → CNN ROI
    head). Writes DIR/labels.json (COCO, `score` per label, masks as RLE where the method has them) and
    DIR/review.csv (one row per image, the ones most worth correcting first, with the reason).

    Example: harvest label samples/images --out runs/labels

    Example: harvest label photos/ --fit seed.json --out runs/labels   (then reuse: --model runs/labels)

    Example: harvest label recording.bag --out runs/labels --workers 2 --every 10
    """
    from harvestcli.commands._console import print_json_line, progress, stdout_console
    from harvestcli.core.cores import usable_cores
    from harvestcli.core.errors import InputError, UsageError

    workers = usable_cores() if workers is None else workers
    method = _resolve_method(method, no_filter=no_filter, model=model)
    if method == "model" and conf is not None and not 0.0 <= conf <= 1.0:
        raise UsageError(f"--conf must be within [0, 1] for --method model (a score), got {conf}")
    if method == "crcnn" and (epochs is not None or fit_imgsz is not None):
        raise UsageError("--epochs and --fit-imgsz apply to --method model")
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fit_seed is not None and model is not None and method == "crcnn":
        raise UsageError("give either --fit SEED.json (learn a new model) or --model M (reuse one), not both")
    if fit_seed is not None and not fit_seed.is_file():
        raise InputError(fit_seed, "no such seed file (--fit wants a COCO JSON with a few images' apple boxes)")
    if method == "model":  # a bad seed or --model fails before DIR is claimed
        from harvestcli.core.label.model_labeller import check_model

        check_model(model)
        if fit_seed is not None:
            from harvestcli.core.label.fit_model import load_seed

            load_seed(fit_seed)
    from harvestcli.core.paths import check_output_dir, claim_output_dir

    check_output_dir(out)  # a wrong-kind output fails now, not after labelling every frame
    if fmt != "coco":
        check_output_dir(out / fmt)
    if overlays:
        check_output_dir(out / "overlays")
    if overwrite and model is not None and Path(out).resolve() in (m := Path(model).resolve(), *m.parents):
        raise UsageError(f"--overwrite would remove --model {model} (it is in {out}); choose another --out")
    claim_output_dir(out, "label", resume=resume, overwrite=overwrite, resumable=True)

    from harvestcli.core.atomic import write_yaml
    from harvestcli.core.io.formats.coco import load_coco, save_coco
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.label import Labeller, default_model_path, fit, load_model, save_model
    from harvestcli.core.label.parallel import label_frames
    from harvestcli.core.label.review import REVIEW_NAME, write_review
    from harvestcli.core.records import CATEGORIES, Annotation, Dataset, ImageEntry

    src = open_source(source, opt.source_options(color_topic=color_topic, recursive=recursive, every=every,
                                                  start=start, end=end, limit=limit,
                                                  depth_topic="none"))
    out.mkdir(parents=True, exist_ok=True)
    console = stdout_console()
    t_fit = 0.0
    fit_info = None
    if method == "model":
        from harvestcli.core.label.model_labeller import ModelLabeller

        if fit_seed is not None:
            from harvestcli.core.label.fit_model import ModelFitConfig, fit_labeller

            t0 = time.perf_counter()
            fit_info = fit_labeller(fit_seed, out, init=model, config=ModelFitConfig(
                epochs=epochs, imgsz=fit_imgsz or 320, threads=workers),
                progress=_FitBar() if not no_progress and not json_out else False)
            t_fit = time.perf_counter() - t0
            if not json_out:
                console.print(f"fitted the labeller on {fit_info['seed_images']} images ({fit_info['seed_boxes']} "
                              f"boxes) in {t_fit:.1f} s → {fit_info['weights']}; score threshold "
                              f"{fit_info['threshold']:.2f}" + (f" (cross-validated per-image F1 {cv_f1:.3f})"
                                                    if (cv_f1 := fit_info["cv"]["f1"]) is not None else ""))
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

        lab_model = fit(fit_seed, config=FitConfig(train_filter=not no_filter))
        model_path = save_model(lab_model, out)
        t_fit = time.perf_counter() - t0
        if not json_out:
            console.print(f"fitted the labeller on {lab_model.info['seed_images']} images "
                          f"({lab_model.info['seed_boxes']} boxes) in {t_fit:.1f} s → {model_path}; "
                          f"score threshold {lab_model.score_threshold:.2f}")
    else:
        model_path = Path(model) if model is not None else default_model_path()
        from harvestcli.core.many import shared

        lab_model = shared(("label", str(model_path)), lambda: load_model(model_path))
        model_path = lab_model.path or model_path
    if method == "crcnn":
        labeller = Labeller(lab_model, use_filter=not no_filter, threads=2)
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

    args = {  # written with labels.json, so it describes the run that made them (see save)
        "command": "label", "source": str(source), "out": str(out), "fit": str(fit_seed) if fit_seed else None,
        "method": method, "model": str(model_path), "filter": labeller is not None and labeller.use_filter,
        "conf": threshold, "format": fmt,
        "resume": resume, "every": every, "start": start, "end": end, "limit": limit, "color_topic": color_topic,
        "workers": workers, "overlays": overlays,
    }
    overlay_dir = out / "overlays" if overlays else None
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
    for frame, labels, review in progress(stream, total=total, description="label", enabled=not no_progress):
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
    if fmt != "coco":
        from harvestcli.core.io.formats import save_dataset

        # image folders: the images go beside the labels (hard links when possible) so the tool opens them
        if src.image_dir is not None:
            save_dataset(ds, out / fmt, fmt=fmt, images="link")
        else:
            save_dataset(ds, out / fmt, fmt=fmt, images="none")
    summary = {
        "command": "label", "labels": str(labels_path), "model": str(model_path), "images": n_new,
        "skipped": skipped, "annotations": n_labels, "total_images": len(images), "total_annotations": len(annotations),
        "method": method, "review": str(out / REVIEW_NAME), "threshold_from": (
            "--conf" if conf is not None else "fit" if (fit_info or (method == "model" and mlab.sidecar)
                                                        or (method == "crcnn" and fit_seed)) else "default"),
        "filter": labeller is not None and labeller.use_filter, "conf": threshold, "format": fmt,
        "fit_s": round(t_fit, 2),
        "seconds": round(elapsed, 2), "s_per_image": round(elapsed / n_new, 4) if n_new else None,
        "workers": workers, "overlays": str(overlay_dir) if overlay_dir else None,
    }
    if json_out:
        print_json_line(summary)
    else:
        console.print(f"labelled {n_new} images ({skipped} already done): {n_labels} apples → {labels_path}; "
                      f"review list → {out / REVIEW_NAME}")
        if overlay_dir is not None:
            console.print(f"overlays → {overlay_dir}")


CRCNN_MARGIN = 0.1  # crcnn: NCC scores within this of the threshold count as near it (review.csv)


def _resolve_method(method: str | None, *, no_filter: bool, model: Path | None) -> str:
    """--method as given, else crcnn for crcnn's own options (--no-filter, a labeller.npz --model), else model."""
    from harvestcli.core.errors import UsageError

    if method is not None:
        method = method.lower()
        if method not in METHODS:
            raise UsageError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
        if method == "model" and no_filter:
            raise UsageError("--no-filter applies to --method crcnn (its CNN ROI head)")
        return method
    if no_filter:
        return "crcnn"
    if model is not None:
        m = Path(model)
        if m.suffix == ".npz" or (m.is_dir() and (m / "labeller.npz").is_file() and not (m / "labeller.pt").is_file()):
            return "crcnn"
    return "model"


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


class _FitBar:
    """Progress of `label --fit` (method model) on stderr: a rich bar on a terminal, else a line every 10 s."""

    def __init__(self) -> None:
        from harvestcli.commands._console import stderr_console

        self.err = stderr_console()
        self.bar = self.task = None
        self.last = 0.0
        self.t0 = time.monotonic()

    def __call__(self, fraction: float, stage: str) -> None:
        now = time.monotonic()
        if self.err.is_terminal:
            if self.bar is None:
                from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

                self.bar = Progress(TextColumn("[bold]fit"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                                    TextColumn("{task.fields[stage]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                                    console=self.err)
                self.bar.start()
                self.task = self.bar.add_task("fit", total=1.0, stage=stage)
            self.bar.update(self.task, completed=fraction, stage=stage)
            if fraction >= 1.0:
                self.bar.stop()
        elif now - self.last >= 10.0 or fraction >= 1.0:
            self.last = now
            self.err.print(f"fit: {fraction:.0%} ({stage}, {now - self.t0:.0f} s)")
