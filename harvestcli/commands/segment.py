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

from harvestcli.commands import _options as opt
from harvestcli.commands import _predict_loop as shared
from harvestcli.commands._options import SourceParams
from harvestcli.commands._predict_loop import NetworkParams

app = typer.Typer()



def default_weights() -> Path:
    """The bundled segmenter (harvestcli/data/dasnet_v2_lwnet.pt); demo, run, and tests, look it up here."""
    from harvestcli.core.detect.run import bundled_weights
    from harvestcli.core.segment.run import BUNDLED_WEIGHTS_NAME

    return bundled_weights(BUNDLED_WEIGHTS_NAME)


def merge_windows(*, parts: list[Path], out: Path, replace: dict) -> dict:
    """--window: the windows' folders of one recording joined into `out` (core/detect/merge.py, with segment's
    writer and its semantic/ PNGs)."""
    from harvestcli.core.detect.merge import merge_parts
    from harvestcli.core.segment.writer import SEMANTIC_DIR, SegmentationWriter

    return merge_parts(parts=parts, out=out, replace=replace, writer=SegmentationWriter, frame_dir=SEMANTIC_DIR)


@app.command("segment")
@opt.many_sources("segment", per_source_files=("mcap_out",), window_merge="harvestcli.commands.segment:merge_windows")
@shared.network_params(weights_help="A DaSNet checkpoint (default: the bundled DaSNet-v2(LW-net)).", found="apples")
@opt.source_params("color_topic", "recursive", "every", "start", "end", "limit")
def segment(
    source: opt.SourceArg,
    out: opt.OutDir,
    net: NetworkParams = NetworkParams(),
    overlays: Annotated[bool, typer.Option("--overlays", help="Draw masks into DIR/overlays/*.jpg.")] = False,
    mcap_out: Annotated[Optional[Path], typer.Option("--mcap-out", help="Write an MCAP log: source images + masks as foxglove.ImageAnnotations.")] = None,
    device: opt.Device = "auto",
    half: Annotated[bool, typer.Option("--half", help="bf16 autocast on CPU (fp16 on CUDA).")] = False,
    resume: opt.Resume = False,
    overwrite: opt.Overwrite = False,
    src_params: SourceParams = SourceParams(),
    no_progress: opt.NoProgress = False,
    json_out: opt.JsonFlag = False,
) -> None:
    """Segment apples (boxes + instance masks) and branches in every frame of SOURCE → DIR/predictions.json
    (COCO with RLE masks) and DIR/semantic/*.png.

    Example:

        harvest segment samples/synth/annotations.json --out runs/seg --overlays

        harvest segment samples/synth_ros1/recording.bag --out runs/bag --mcap-out runs/bag/masks.mcap
    """
    omp_wait = shared.prefer_passive_openmp()  # before torch loads, as harvest detect
    from harvestcli.core.detect.predictor import PredictConfig
    from harvestcli.core.segment.run import run_segment

    out = shared.claim_outputs(out, "segment", subdirs=["semantic", "overlays"] if overlays else ["semantic"],
                               resume=resume, overwrite=overwrite, mcap_out=mcap_out)
    conf, max_det = opt.conf_and_max_det(net.conf, net.max_det, val=net.val)
    config = PredictConfig(conf_thr=conf, iou_thr=net.iou, imgsz=net.imgsz, batch=net.batch, half=half, device=device,
                           max_det=max_det)
    summary = run_segment(
        source, out=out, config=config, options=src_params.options(depth_topic="none"), weights=net.weights,
        bundled=default_weights(), resume=resume, overlays=overlays, mcap_out=mcap_out,
        args={**shared.source_args(src_params), "omp_wait_policy": omp_wait},
        progress=shared.images_progress(enabled=not no_progress))
    shared.render_summary(summary, verb="segmented", json_out=json_out)
