"""`harvest detect SOURCE --out DIR`: apple boxes on every frame → DIR/predictions.json (COCO dataset form).

Optional outputs: DIR/overlays/NAME.jpg (boxes and scores drawn), and an MCAP log (`--mcap-out`) with the source
images as foxglove.CompressedImage (or RawImage) and foxglove.ImageAnnotations on the same stamps, which
opens in Foxglove's Image panel.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from harvestcli.commands import _options as opt
from harvestcli.commands import _predict_loop as shared
from harvestcli.commands._console import stderr_console
from harvestcli.commands._options import SourceParams
from harvestcli.commands._predict_loop import NetworkParams

app = typer.Typer()



def default_weights() -> Path:
    """The bundled detector (harvestcli/data/lednet_lwnet.pt); export, and tests, look it up here."""
    from harvestcli.core.detect.run import bundled_weights

    return bundled_weights()


@app.command("detect")
@opt.many_sources("detect", per_source_files=("mcap_out",), window_merge="harvestcli.core.detect.merge:merge_parts")
@shared.network_params(weights_help="A harvestcli checkpoint (default: the bundled LedNet(LW-net) detector).", found="boxes")
@opt.source_params("color_topic", "recursive", "every", "start", "end", "limit")
def detect(
    source: opt.SourceArg,
    out: opt.OutDir,
    net: NetworkParams = NetworkParams(),
    tile: Annotated[Optional[int], typer.Option("--tile", min=32, max=16384, help="Cut frames larger than this many pixels into overlapping tiles (e.g. 640 for full-resolution photos), merged with NMS.")] = None,
    tile_overlap: Annotated[float, typer.Option("--tile-overlap", min=0.0, max=0.9, callback=opt.finite, help="Fraction of a tile its neighbours share.")] = 0.25,
    overlays: Annotated[bool, typer.Option("--overlays", help="Draw boxes and scores into DIR/overlays/*.jpg.")] = False,
    mcap_out: Annotated[Optional[Path], typer.Option("--mcap-out", help="Write an MCAP log: source images + foxglove.ImageAnnotations.")] = None,
    mcap_images: Annotated[str, typer.Option("--mcap-images", help="Image messages in --mcap-out: jpeg, png (CompressedImage) or raw (RawImage rgb8).")] = "jpeg",
    device: opt.Device = "auto",
    half: Annotated[bool, typer.Option("--half", help="bf16 autocast on CPU (fp16 on CUDA): faster, slightly different scores.")] = False,
    resume: opt.Resume = False,
    overwrite: opt.Overwrite = False,
    src_params: SourceParams = SourceParams(),
    no_progress: opt.NoProgress = False,
    json_out: opt.JsonFlag = False,
) -> None:
    """Detect apples in every frame of SOURCE; boxes → DIR/predictions.json (COCO, with scores).

    Example:

        harvest detect samples/orchard/images --out runs/detect --overlays

        harvest detect samples/synth_ros1/recording.bag --out runs/bag --mcap-out runs/bag/detections.mcap

        harvest detect photos/ --out runs/photos --tile 640
    """
    omp_wait = shared.prefer_passive_openmp()
    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.detect.run import MCAP_IMAGE_FORMATS, run_detect
    from harvestcli.core.errors import UsageError

    if mcap_images not in MCAP_IMAGE_FORMATS:
        raise UsageError(f"--mcap-images must be one of {', '.join(MCAP_IMAGE_FORMATS)}, got {mcap_images!r}")
    out = shared.claim_outputs(out, "detect", subdirs=["overlays"] if overlays else [], resume=resume,
                               overwrite=overwrite, mcap_out=mcap_out)
    conf, max_det = opt.conf_and_max_det(net.conf, net.max_det, val=net.val)
    config = PredictConfig(conf_thr=conf, iou_thr=net.iou, imgsz=net.imgsz, batch=net.batch, half=half, device=device,
                           max_det=max_det, tile=tile, tile_overlap=tile_overlap)
    summary = run_detect(
        source, out=out, config=config, options=src_params.options(depth_topic="none"), weights=net.weights,
        bundled=default_weights(), resume=resume, overlays=overlays, mcap_out=mcap_out, mcap_images=mcap_images,
        args={"omp_wait_policy": omp_wait, **shared.source_args(src_params)},
        progress=shared.images_progress(enabled=not no_progress),
        warn=lambda note: stderr_console().print(f"warning: {note}", markup=False))
    shared.render_summary(summary, verb="detected", json_out=json_out)
