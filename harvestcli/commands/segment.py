"""`harvest segment SOURCE --out DIR`: apple boxes, apple instance masks and branch masks on every frame.

Writes DIR/predictions.json (COCO dataset form: boxes, scores, RLE `segmentation`; image entries with
`semantic_file`), DIR/semantic/NAME.png (0 background, 1 apple, 2 branch, the frame's size), optionally
DIR/overlays/NAME.jpg (each apple in its own colour, branches in one colour) and an MCAP log (`--mcap-out`) with
the source images and the masks as foxglove.ImageAnnotations.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands._console import print_json_line, stdout_console
from harvestcli.commands._predict_loop import images_progress, prefer_passive_openmp
from harvestcli.commands._options import ColorTopic, Device, End, Every, JsonFlag, Limit, NoProgress, OutDir, Overwrite, Recursive, Resume, SourceArg, Start, source_options
from harvestcli.commands._options import MAX_IMGSZ, ValFlag, many_sources, conf_and_max_det, finite, positive, stride32

app = typer.Typer()


def default_weights() -> Path:
    """The bundled segmenter (harvestcli/data/dasnet_v2_lwnet.pt); demo, run, and tests, look it up here."""
    from harvestcli.core.detect.run import bundled_weights
    from harvestcli.core.segment.run import BUNDLED_WEIGHTS_NAME

    return bundled_weights(BUNDLED_WEIGHTS_NAME)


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
    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.paths import check_output_dir, claim_output_dir, claim_output_file
    from harvestcli.core.segment.run import run_segment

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
    options = source_options(color_topic=color_topic, recursive=recursive, every=every, start=start, end=end,
                             limit=limit, depth_topic="none")
    summary = run_segment(
        source, out=out, config=config, options=options, weights=weights, bundled=default_weights(), resume=resume,
        overlays=overlays, mcap_out=mcap_out,
        args={"color_topic": color_topic, "recursive": recursive, "every": every, "start": start, "end": end,
              "limit": limit, "omp_wait_policy": omp_wait},
        progress=images_progress(enabled=not no_progress))
    if json_out:
        print_json_line(summary.as_dict())
        return
    rate = f" ({summary.images_per_s} images/s)" if summary.images_per_s else ""
    skipped = f", {summary.skipped} already done" if summary.skipped else ""
    con = stdout_console()
    con.print(f"segmented {summary.annotations} apples in {summary.images} images{skipped}{rate} → "
              f"{summary.predictions}, semantic masks → {summary.semantic_dir}")
    if summary.overlays is not None:
        con.print(f"overlays → {summary.overlays}")
    if summary.mcap is not None:
        con.print(f"Foxglove MCAP → {summary.mcap}")
