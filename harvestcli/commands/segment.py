"""`harvest segment SOURCE --out DIR`: apple boxes, apple instance masks and branch masks on every frame.

Writes DIR/predictions.json (COCO dataset form: boxes, scores, RLE `segmentation`; image entries with
`semantic_file`), DIR/semantic/NAME.png (0 background, 1 apple, 2 branch, the frame's size), optionally
DIR/overlays/NAME.jpg (each apple in its own colour, branches in one colour) and an MCAP log (`--mcap-out`) with
the source images and the masks as foxglove.ImageAnnotations.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from harvestcli.commands._console import print_json_line, stdout_console
from harvestcli.commands._predict_loop import predict_frames, prefer_passive_openmp
from harvestcli.commands._options import ColorTopic, Device, End, Every, JsonFlag, Limit, NoProgress, OutDir, Overwrite, Recursive, Resume, SourceArg, Start, source_options
from harvestcli.commands._options import MAX_IMGSZ, ValFlag, many_sources, conf_and_max_det, finite, positive, stride32

app = typer.Typer()

DEFAULT_WEIGHTS_NAME = "dasnet_v2_lwnet.pt"
IMAGE_SOURCE_PERIOD_NS = 100_000_000  # image folders have no stamps: frames are laid 0.1 s apart in the MCAP


def default_weights() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / DEFAULT_WEIGHTS_NAME


@app.command("segment")
@many_sources("segment", per_source_files=("mcap_out",))
def segment(
    source: SourceArg,
    out: OutDir,
    weights: Annotated[Optional[Path], typer.Option("--weights", "-w", help="A DaSNet checkpoint (default: the bundled DaSNet-v2(LW-net)).")] = None,
    conf: Annotated[Optional[float], typer.Option("--conf", min=0.0, max=1.0, callback=finite, show_default=False, help="Keep apples scoring at least this [default: 0.5; 0.001 with --val].")] = None,
    iou: Annotated[float, typer.Option("--iou", max=1.0, callback=positive, help="NMS IoU threshold.")] = 0.45,
    imgsz: Annotated[Optional[int], typer.Option("--imgsz", min=32, max=MAX_IMGSZ, callback=stride32, help="Network input's longer side, a multiple of 32 (default: the checkpoint's validation size, else 640).")] = None,
    batch: Annotated[int, typer.Option("--batch", min=1, max=1024, help="Frames per forward pass.")] = 4,
    max_det: Annotated[Optional[int], typer.Option("--max-det", min=1, max=100000, show_default=False, help="At most this many apples per frame [default: 300].")] = None,
    val: ValFlag = False,
    overlays: Annotated[bool, typer.Option("--overlays", help="Draw masks into DIR/overlays/*.jpg.")] = False,
    mcap_out: Annotated[Optional[Path], typer.Option("--mcap-out", help="Write an MCAP log: source images + masks as foxglove.ImageAnnotations.")] = None,
    device: Device = "auto",
    half: Annotated[bool, typer.Option("--half", help="bf16 autocast on CPU (fp16 on CUDA).")] = False,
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
    """Segment apples (boxes + instance masks) and branches in every frame of SOURCE → DIR/predictions.json
    (COCO with RLE masks) and DIR/semantic/*.png.

    Example:

        harvest segment samples/synth/annotations.json --out runs/seg --overlays

        harvest segment samples/synth_ros1/recording.bag --out runs/bag --mcap-out runs/bag/masks.mcap
    """
    omp_wait = prefer_passive_openmp()  # before torch loads, as harvest detect
    from harvestcli.core.atomic import write_yaml
    from harvestcli.core.errors import InputError
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.nn.allocator import retain_freed_memory
    from harvestcli.core.paths import check_output_dir, claim_output_dir, claim_output_file
    from harvestcli.core.detect.predictor import PredictConfig, model_summary
    from harvestcli.core.segment.predictor import Segmenter, SegmentationWriter

    check_output_dir(out)  # a wrong-kind output fails now, not after the whole run
    check_output_dir(out / "semantic")
    if overlays:
        check_output_dir(out / "overlays")
    out = claim_output_dir(out, "segment", resume=resume, overwrite=overwrite, resumable=True)
    if mcap_out is not None:
        claim_output_file(mcap_out, resume=resume, overwrite=overwrite, resumable=True, option="--mcap-out")
    conf, max_det = conf_and_max_det(conf, max_det, val=val)
    config = PredictConfig(conf_thr=conf, iou_thr=iou, imgsz=imgsz, batch=batch, half=half, device=device,
                           max_det=max_det)
    if weights is None:
        weights = default_weights()
        if not weights.is_file():
            raise InputError(weights, "the bundled default segmenter is not installed; pass --weights W "
                             "(a checkpoint from `harvest train --model dasnet-v2`)")
    src = open_source(source, source_options(color_topic=color_topic, recursive=recursive, every=every, start=start,
                                             end=end, limit=limit, depth_topic="none"))
    retain_freed_memory()  # frame after frame the same buffers: keep them mapped
    from harvestcli.core.many import shared

    segmenter = shared(("segment", str(weights), repr(config)), lambda: Segmenter.load(weights, config=config))
    settings = {"source": str(Path(source).resolve()), "weights": str(Path(weights).resolve()), "conf": conf,
                "iou": iou, "imgsz": segmenter.imgsz, "half": half, "max_det": max_det}
    writer = SegmentationWriter(out, settings=settings, resume=resume, image_dir=src.image_dir)
    overlay_dir = out / "overlays" if overlays else None

    def draw(seg):
        from harvestcli.core.render.segmentation import draw_segmentation

        return draw_segmentation(seg.frame.color, masks=seg.masks, boxes_xyxy=seg.boxes_xyxy, scores=seg.scores,
                                 semantic=seg.semantic)

    done = predict_frames(
        segmenter.stream(src.frames(), skip=writer.previous if resume else None), writer=writer,
        total=src.count_hint(), description="segment", no_progress=no_progress,
        info={"description": "harvest segment", "model": model_summary(segmenter)}, overlay_dir=overlay_dir,
        draw=draw, mcap_out=mcap_out, log_frame=_log_frame)
    # written with the outputs, so it describes the run that made them (a run failing on bad input leaves the
    # earlier run's args.yaml beside the earlier run's predictions)
    write_yaml(out / "args.yaml", {
        "command": "segment", "source": str(source), "out": str(out), "weights": str(weights), "conf": conf,
        "iou": iou, "imgsz": segmenter.imgsz, "batch": batch, "max_det": max_det, "overlays": overlays,
        "mcap_out": str(mcap_out) if mcap_out else None, "device": device, "half": half, "resume": resume,
        "color_topic": color_topic, "recursive": recursive, "every": every, "start": start, "end": end,
        "limit": limit, "omp_wait_policy": omp_wait,
    })
    n_new, n_skipped, n_apples, elapsed, counts = done.images, done.skipped, done.found, done.seconds, done.counts
    summary: dict[str, Any] = {
        "command": "segment", "predictions": str(writer.path), "semantic_dir": str(out / "semantic"),
        "images": n_new, "skipped": n_skipped, "annotations": n_apples, "total_images": counts["images"],
        "total_annotations": counts["annotations"], "weights": str(weights), **model_summary(segmenter),
        "conf": conf, "iou": iou, "batch": batch, "seconds": round(elapsed, 3),
        "images_per_s": round(n_new / elapsed, 2) if n_new and elapsed > 0 else None,
        "timings_s": segmenter.timings.as_dict(), "overlays": str(overlay_dir) if overlay_dir else None,
        "mcap": str(mcap_out) if mcap_out else None,
    }
    if json_out:
        print_json_line(summary)
        return
    rate = f" ({summary['images_per_s']} images/s)" if summary["images_per_s"] else ""
    skipped = f", {n_skipped} already done" if n_skipped else ""
    con = stdout_console()
    con.print(f"segmented {n_apples} apples in {n_new} images{skipped}{rate} → {writer.path}, "
              f"semantic masks → {out / 'semantic'}")
    if overlay_dir is not None:
        con.print(f"overlays → {overlay_dir}")
    if mcap_out is not None:
        con.print(f"Foxglove MCAP → {mcap_out}")


def _log_frame(log, seg, *, index: int) -> None:
    from harvestcli.core.io.writers import foxglove as fx
    from harvestcli.core.render.segmentation import segmentation_annotations

    frame = seg.frame
    stamp = frame.stamp_ns if frame.topic else index * IMAGE_SOURCE_PERIOD_NS
    topic = frame.topic or "/camera/image"
    log.write(topic, fx.compressed_image(frame.color, stamp_ns=stamp, frame_id=frame.frame_id or "camera"),
              schema_name="foxglove.CompressedImage", stamp_ns=stamp)
    log.write(f"{topic.rstrip('/')}/annotations",
              segmentation_annotations(masks=seg.masks, boxes_xyxy=seg.boxes_xyxy, scores=seg.scores,
                                       semantic=seg.semantic, stamp_ns=stamp),
              schema_name="foxglove.ImageAnnotations", stamp_ns=stamp)
