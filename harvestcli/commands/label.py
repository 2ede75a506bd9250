"""`harvest label`: automatic apple labels (the thesis's C-RCNN labeller) → DIR/labels.json."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands import _options as opt
from harvestcli.core.cores import DEFAULT_WORKERS

app = typer.Typer()

FORMATS = ("coco", "yolo", "voc", "labelme", "cvat")
CHECKPOINT_EVERY = 50  # frames between intermediate writes of labels.json (what --resume picks up)


@app.command("label")
@opt.many_sources("label")
def label(
    source: opt.SourceArg,
    out: opt.OutDir,
    fit_seed: Annotated[Optional[Path], typer.Option("--fit", help="Learn the labeller from this COCO file of a few "
                                                    "images with their apples boxed; saves DIR/labeller.npz.")] = None,
    model: Annotated[Optional[Path], typer.Option("--model", help="A labeller.npz (or its folder) from an earlier "
                                                 "--fit. Default: the built-in model.")] = None,
    no_filter: Annotated[bool, typer.Option("--no-filter", help="Skip the CNN ROI head: no fruit check, no box regression (no torch).")] = False,
    conf: Annotated[Optional[float], typer.Option("--conf", min=-1.0, max=1.0, callback=opt.finite, help="Keep labels with NCC score >= this "
                                                 "(default: the threshold chosen when the model was fitted).")] = None,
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
    """Label apples automatically: pixel classes (CCV + HOG, Gaussian mixtures) → patches + circle Hough →
    NCC box refinement → CNN ROI head (drops non-fruit ROIs, regresses the box onto the fruit). Writes
    DIR/labels.json (COCO, `score` = NCC per label).

    Example: harvest label samples/images --out runs/labels

    Example: harvest label photos/ --fit seed.json --out runs/labels   (then reuse: --model runs/labels)

    Example: harvest label recording.bag --out runs/labels --workers 2 --every 10
    """
    from harvestcli.commands._console import print_json_line, progress, stdout_console
    from harvestcli.core.cores import usable_cores
    from harvestcli.core.errors import InputError, UsageError

    workers = usable_cores() if workers is None else workers
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fit_seed is not None and model is not None:
        raise UsageError("give either --fit SEED.json (learn a new model) or --model M (reuse one), not both")
    if fit_seed is not None and not fit_seed.is_file():
        raise InputError(fit_seed, "no such seed file (--fit wants a COCO JSON with a few images' apple boxes)")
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
    from harvestcli.core.records import CATEGORIES, Annotation, Dataset, ImageEntry

    src = open_source(source, opt.source_options(color_topic=color_topic, recursive=recursive, every=every,
                                                  start=start, end=end, limit=limit,
                                                  depth_topic="none"))
    out.mkdir(parents=True, exist_ok=True)
    console = stdout_console()
    t_fit = 0.0
    if fit_seed is not None:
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
        "model": str(model_path), "filter": labeller.use_filter, "conf": threshold, "format": fmt,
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
                       info={"description": "harvest label (automatic labels)", "labeller": str(model_path),
                             "score": "NCC of the template refinement", "conf": threshold},
                       root=src.image_dir)  # save_coco records it as info.image_root: readers find the images

    def save(ds: Dataset) -> None:
        save_coco(labels_path, ds)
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

    stream = label_frames(todo(), labeller=labeller, model_path=Path(model_path), min_score=threshold, workers=workers)
    total = src.count_hint()
    if total is not None:
        total = max(0, total - len(done))
    for frame, labels in progress(stream, total=total, description="label", enabled=not no_progress):
        extra = {}
        if frame.topic:
            extra = {"source": frame.source, "topic": frame.topic, "stamp_ns": frame.stamp_ns}
        entry = ImageEntry(id=next_image, file_name=frame.key, width=frame.width, height=frame.height, extra=extra)
        next_image += 1
        images.append(entry)
        for lab in labels:
            x0, y0, x1, y1 = lab.box_xyxy
            ann_extra = {"source": "auto"}
            if lab.fruit_prob is not None:
                ann_extra["fruit_prob"] = round(lab.fruit_prob, 4)
            annotations.append(Annotation(id=next_ann, image_id=entry.id, category_id=1,
                                          bbox_xywh=(round(x0, 2), round(y0, 2), round(x1 - x0, 2), round(y1 - y0, 2)),
                                          score=round(lab.score, 4), extra=ann_extra))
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
        "filter": labeller.use_filter, "conf": threshold, "format": fmt, "fit_s": round(t_fit, 2),
        "seconds": round(elapsed, 2), "s_per_image": round(elapsed / n_new, 4) if n_new else None,
        "workers": workers, "overlays": str(overlay_dir) if overlay_dir else None,
    }
    if json_out:
        print_json_line(summary)
    else:
        console.print(f"labelled {n_new} images ({skipped} already done): {n_labels} apples → {labels_path}")
        if overlay_dir is not None:
            console.print(f"overlays → {overlay_dir}")
