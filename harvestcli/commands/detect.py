"""`harvest detect SOURCE --out DIR`: apple boxes on every frame → DIR/predictions.json (COCO dataset form).

Optional outputs: DIR/overlays/NAME.jpg (boxes and scores drawn), and an MCAP log (`--mcap-out`) with the source
images as foxglove.CompressedImage (or RawImage) and foxglove.ImageAnnotations on the same stamps, which
opens in Foxglove's Image panel.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from harvestcli.commands._console import print_json_line, stderr_console, stdout_console
from harvestcli.commands._predict_loop import predict_frames, prefer_passive_openmp
from harvestcli.commands._options import ColorTopic, Device, End, Every, JsonFlag, Limit, NoProgress, OutDir, Overwrite, Recursive, Resume, SourceArg, Start, source_options
from harvestcli.commands._options import MAX_IMGSZ, ValFlag, many_sources, conf_and_max_det, finite, positive, stride32

app = typer.Typer()

DEFAULT_WEIGHTS_NAME = "lednet_lwnet.pt"
MCAP_IMAGE_FORMATS = ("jpeg", "png", "raw")
IMAGE_SOURCE_PERIOD_NS = 100_000_000  # image folders have no stamps: frames are laid 0.1 s apart in the MCAP


def default_weights() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / DEFAULT_WEIGHTS_NAME


@app.command("detect")
@many_sources("detect", per_source_files=("mcap_out",))
def detect(
    source: SourceArg,
    out: OutDir,
    weights: Annotated[Optional[Path], typer.Option("--weights", "-w", help="A harvestcli checkpoint (default: the bundled LedNet(LW-net) detector).")] = None,
    conf: Annotated[Optional[float], typer.Option("--conf", min=0.0, max=1.0, callback=finite, show_default=False, help="Keep boxes scoring at least this [default: 0.5; 0.001 with --val].")] = None,
    iou: Annotated[float, typer.Option("--iou", max=1.0, callback=positive, help="NMS IoU threshold.")] = 0.45,
    imgsz: Annotated[Optional[int], typer.Option("--imgsz", min=32, max=MAX_IMGSZ, callback=stride32, help="Network input's longer side, a multiple of 32 (default: the checkpoint's validation size, else 640).")] = None,
    batch: Annotated[int, typer.Option("--batch", min=1, max=1024, help="Frames per forward pass.")] = 4,
    max_det: Annotated[Optional[int], typer.Option("--max-det", min=1, max=100000, show_default=False, help="At most this many boxes per frame [default: 300].")] = None,
    val: ValFlag = False,
    tile: Annotated[Optional[int], typer.Option("--tile", min=32, max=16384, help="Cut frames larger than this many pixels into overlapping tiles (e.g. 640 for full-resolution photos), merged with NMS.")] = None,
    tile_overlap: Annotated[float, typer.Option("--tile-overlap", min=0.0, max=0.9, callback=finite, help="Fraction of a tile its neighbours share.")] = 0.25,
    overlays: Annotated[bool, typer.Option("--overlays", help="Draw boxes and scores into DIR/overlays/*.jpg.")] = False,
    mcap_out: Annotated[Optional[Path], typer.Option("--mcap-out", help="Write an MCAP log: source images + foxglove.ImageAnnotations.")] = None,
    mcap_images: Annotated[str, typer.Option("--mcap-images", help="Image messages in --mcap-out: jpeg, png (CompressedImage) or raw (RawImage rgb8).")] = "jpeg",
    device: Device = "auto",
    half: Annotated[bool, typer.Option("--half", help="bf16 autocast on CPU (fp16 on CUDA): faster, slightly different scores.")] = False,
    resume: Resume = False,
    overwrite: Overwrite = False,
    color_topic: ColorTopic = None,
    recursive: Recursive = False,
    every: Every = 1,
    start: Start = None,
    end: End = None,
    limit: Limit = None,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Detect apples in every frame of SOURCE; boxes → DIR/predictions.json (COCO, with scores).

    Example:

        harvest detect samples/orchard/images --out runs/detect --overlays

        harvest detect samples/synth_ros1/recording.bag --out runs/bag --mcap-out runs/bag/detections.mcap

        harvest detect photos/ --out runs/photos --tile 640
    """
    omp_wait = prefer_passive_openmp()
    from harvestcli.core.errors import InputError, UsageError
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.nn.allocator import retain_freed_memory
    from harvestcli.core.paths import check_output_dir, claim_output_dir, claim_output_file
    from harvestcli.core.detect.predictor import Detector, PredictConfig, PredictionsWriter, model_summary

    if mcap_images not in MCAP_IMAGE_FORMATS:
        raise UsageError(f"--mcap-images must be one of {', '.join(MCAP_IMAGE_FORMATS)}, got {mcap_images!r}")
    check_output_dir(out)  # a wrong-kind output fails now, not after the whole run
    if overlays:
        check_output_dir(out / "overlays")
    out = claim_output_dir(out, "detect", resume=resume, overwrite=overwrite, resumable=True)
    if mcap_out is not None:
        claim_output_file(mcap_out, resume=resume, overwrite=overwrite, resumable=True, option="--mcap-out")
    conf, max_det = conf_and_max_det(conf, max_det, val=val)
    config = PredictConfig(conf_thr=conf, iou_thr=iou, imgsz=imgsz, batch=batch, half=half, device=device,
                           max_det=max_det, tile=tile, tile_overlap=tile_overlap)
    if weights is None:
        weights = default_weights()
        if not weights.is_file():
            raise InputError(weights, "the bundled default detector is not installed; pass --weights W "
                             "(a checkpoint from `harvest train`)")
    src = open_source(source, source_options(color_topic=color_topic, recursive=recursive, every=every, start=start,
                                             end=end, limit=limit, depth_topic="none"))
    for note in src.notes:  # e.g. --color-topic naming a depth topic
        stderr_console().print(f"warning: {note}", markup=False)
    retain_freed_memory()  # frame after frame the same buffers: keep them mapped
    from harvestcli.core.many import shared

    detector = shared(("detect", str(weights), repr(config)), lambda: Detector.load(weights, config=config))
    settings = {"source": str(Path(source).resolve()), "weights": str(Path(weights).resolve()), "conf": conf,
                "iou": iou, "imgsz": detector.imgsz, "half": half, "max_det": max_det, "tile": tile,
                "tile_overlap": tile_overlap if tile else None}
    writer = PredictionsWriter(out, settings=settings, resume=resume, image_dir=src.image_dir)


    overlay_dir = out / "overlays" if overlays else None
    names = {int(c): n for c, n in zip(detector.category_ids, detector.model_config.category_names)}

    def draw(det):
        from harvestcli.core.render import draw_detections

        labels = [names.get(int(c), str(c)) for c in det.category_ids] if len(names) > 1 else None
        return draw_detections(det.frame.color, det.boxes_xyxy, det.scores, labels=labels)

    done = predict_frames(
        detector.stream(src.frames(), skip=writer.previous if resume else None), writer=writer,
        total=src.count_hint(), description="detect", no_progress=no_progress,
        info={"description": "harvest detect", "model": model_summary(detector)}, overlay_dir=overlay_dir,
        draw=draw, mcap_out=mcap_out,
        log_frame=lambda log, det, index: _log_frame(log, det, index=index, image_format=mcap_images))
    # written with the outputs, so it describes the run that made them (a run failing on bad input leaves the
    # earlier run's args.yaml beside the earlier run's predictions)
    from harvestcli.core.atomic import write_yaml

    write_yaml(out / "args.yaml", {
        "command": "detect", "source": str(source), "out": str(out), "weights": str(weights), "conf": conf, "iou": iou,
        "imgsz": detector.imgsz, "batch": batch, "max_det": max_det, "tile": tile, "tile_overlap": tile_overlap,
        "overlays": overlays,
        "mcap_out": str(mcap_out) if mcap_out else None, "mcap_images": mcap_images, "device": device, "half": half,
        "resume": resume, "omp_wait_policy": omp_wait, "color_topic": color_topic, "recursive": recursive,
        "every": every, "start": start,
        "end": end, "limit": limit,
    })
    n_new, n_skipped, n_boxes, elapsed, counts = done.images, done.skipped, done.found, done.seconds, done.counts
    t = detector.timings
    summary: dict[str, Any] = {
        "command": "detect", "predictions": str(writer.path), "images": n_new, "skipped": n_skipped,
        "annotations": n_boxes, "total_images": counts["images"], "total_annotations": counts["annotations"],
        "weights": str(weights), **model_summary(detector), "conf": conf, "iou": iou, "batch": batch,
        "seconds": round(elapsed, 3), "images_per_s": round(n_new / elapsed, 2) if n_new and elapsed > 0 else None,
        "timings_s": t.as_dict(), "overlays": str(overlay_dir) if overlay_dir else None,
        "mcap": str(mcap_out) if mcap_out else None,
    }
    if json_out:
        print_json_line(summary)
    else:
        rate = f" ({summary['images_per_s']} images/s)" if summary["images_per_s"] else ""
        skipped = f", {n_skipped} already done" if n_skipped else ""
        stdout_console().print(f"detected {n_boxes} apples in {n_new} images{skipped}{rate} → {writer.path}")
        if overlay_dir is not None:
            stdout_console().print(f"overlays → {overlay_dir}")
        if mcap_out is not None:
            stdout_console().print(f"Foxglove MCAP → {mcap_out}")


def _log_frame(log, det, *, index: int, image_format: str) -> None:
    from harvestcli.core.io.writers import foxglove as fx

    frame = det.frame
    stamp = frame.stamp_ns if frame.topic else index * IMAGE_SOURCE_PERIOD_NS
    topic = frame.topic or "/camera/image"
    frame_id = frame.frame_id or "camera"
    if image_format == "raw":
        log.write(topic, fx.raw_image(frame.color, stamp_ns=stamp, frame_id=frame_id), schema_name="foxglove.RawImage",
                  stamp_ns=stamp)
    else:
        log.write(topic, fx.compressed_image(frame.color, stamp_ns=stamp, frame_id=frame_id, fmt=image_format),
                  schema_name="foxglove.CompressedImage", stamp_ns=stamp)
    log.write(f"{topic.rstrip('/')}/annotations", fx.detection_annotations(det.boxes_xyxy, det.scores, stamp_ns=stamp),
              schema_name="foxglove.ImageAnnotations", stamp_ns=stamp)
