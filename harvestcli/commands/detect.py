"""`harvest detect SOURCE --out DIR`: apple boxes on every frame → DIR/predictions.json (COCO dataset form).

Optional outputs: DIR/overlays/NAME.jpg (boxes and scores drawn), and an MCAP log (`--mcap-out`) with the source
images as foxglove.CompressedImage (or RawImage) and foxglove.ImageAnnotations on the same stamps, which
opens in Foxglove's Image panel.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands._console import print_json_line, stderr_console, stdout_console
from harvestcli.commands._predict_loop import images_progress, prefer_passive_openmp
from harvestcli.commands._options import ColorTopic, Device, End, Every, JsonFlag, Limit, NoProgress, OutDir, Overwrite, Recursive, Resume, SourceArg, Start, source_options
from harvestcli.commands._options import MAX_IMGSZ, ValFlag, many_sources, conf_and_max_det, finite, positive, stride32

app = typer.Typer()


def default_weights() -> Path:
    """The bundled detector (harvestcli/data/lednet_lwnet.pt); export, and tests, look it up here."""
    from harvestcli.core.detect.run import bundled_weights

    return bundled_weights()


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
    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.detect.run import MCAP_IMAGE_FORMATS, run_detect
    from harvestcli.core.errors import UsageError
    from harvestcli.core.paths import check_output_dir, claim_output_dir, claim_output_file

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
    options = source_options(color_topic=color_topic, recursive=recursive, every=every, start=start, end=end,
                             limit=limit, depth_topic="none")
    summary = run_detect(
        source, out=out, config=config, options=options, weights=weights, bundled=default_weights(), resume=resume,
        overlays=overlays, mcap_out=mcap_out, mcap_images=mcap_images,
        args={"omp_wait_policy": omp_wait, "color_topic": color_topic, "recursive": recursive, "every": every,
              "start": start, "end": end, "limit": limit},
        progress=images_progress(enabled=not no_progress),
        warn=lambda note: stderr_console().print(f"warning: {note}", markup=False))
    if json_out:
        print_json_line(summary.as_dict())
        return
    rate = f" ({summary.images_per_s} images/s)" if summary.images_per_s else ""
    skipped = f", {summary.skipped} already done" if summary.skipped else ""
    con = stdout_console()
    con.print(f"detected {summary.annotations} apples in {summary.images} images{skipped}{rate} → "
              f"{summary.predictions}")
    if summary.overlays is not None:
        con.print(f"overlays → {summary.overlays}")
    if summary.mcap is not None:
        con.print(f"Foxglove MCAP → {summary.mcap}")
