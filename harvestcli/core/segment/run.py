"""`harvest segment` as one call: weights → segmenter → every frame of the SOURCE → DIR/predictions.json (RLE
masks), DIR/semantic/*.png, optional overlays and Foxglove MCAP, DIR/args.yaml, and the summary the command
renders (`core.detect.run.PredictSummary`, with `semantic_dir`).

The command has claimed DIR (and --mcap-out) before; progress goes through `progress` (core never prints).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harvestcli.core.detect.predictor import PredictConfig
from harvestcli.core.detect.run import PredictSummary, bundled_weights, summarise, weights_or_bundled
from harvestcli.core.progress import ProgressFn

if TYPE_CHECKING:
    from harvestcli.core.io.sources import SourceOptions

BUNDLED_WEIGHTS_NAME = "dasnet_v2_lwnet.pt"


def run_segment(source: str | Path, *, out: Path, config: PredictConfig, options: SourceOptions,
                weights: Path | None = None, bundled: Path | None = None, resume: bool = False, overlays: bool = False,
                mcap_out: Path | None = None, args: Mapping[str, Any] | None = None,
                progress: ProgressFn | None = None) -> PredictSummary:
    """Segment every frame of `source` (opened with the SourceOptions `options`) into `out`; `weights` None:
    `bundled` (default: the bundled DaSNet-v2). `args`: the command's other settings, recorded in args.yaml
    after the run's own."""
    from harvestcli.core.atomic import write_yaml
    from harvestcli.core.detect.loop import predict_frames
    from harvestcli.core.detect.predictor import model_summary
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.many import shared
    from harvestcli.core.nn.allocator import retain_freed_memory
    from harvestcli.core.segment.predictor import Segmenter
    from harvestcli.core.segment.writer import SEMANTIC_DIR, SegmentationWriter

    weights = weights_or_bundled(weights, bundled=bundled or bundled_weights(BUNDLED_WEIGHTS_NAME),
                                 missing="the bundled default segmenter is not installed; pass --weights W "
                                         "(a checkpoint from `harvest train --model dasnet-v2`)")
    src = open_source(source, options)
    retain_freed_memory()  # frame after frame the same buffers: keep them mapped
    segmenter = shared(("segment", str(weights), repr(config)), lambda: Segmenter.load(weights, config=config))
    settings = {"source": str(Path(source).resolve()), "weights": str(Path(weights).resolve()),
                "conf": config.conf_thr, "iou": config.iou_thr, "imgsz": segmenter.imgsz, "half": config.half,
                "max_det": config.max_det}
    writer = SegmentationWriter(out, settings=settings, resume=resume, image_dir=src.image_dir)
    overlay_dir = out / "overlays" if overlays else None

    def draw(seg):
        from harvestcli.core.render.segmentation import draw_segmentation

        return draw_segmentation(seg.frame.color, masks=seg.masks, boxes_xyxy=seg.boxes_xyxy, scores=seg.scores,
                                 semantic=seg.semantic)

    done = predict_frames(
        segmenter.stream(src.frames(), skip=writer.previous if resume else None), writer=writer,
        total=src.count_hint(), stage="segment", progress=progress,
        info={"description": "harvest segment", "model": model_summary(segmenter)}, overlay_dir=overlay_dir,
        draw=draw, mcap_out=mcap_out, log_frame=_log_frame)
    # written with the outputs, so it describes the run that made them (a run failing on bad input leaves the
    # earlier run's args.yaml beside the earlier run's predictions)
    write_yaml(out / "args.yaml", {
        "command": "segment", "source": str(source), "out": str(out), "weights": str(weights),
        "conf": config.conf_thr, "iou": config.iou_thr, "imgsz": segmenter.imgsz, "batch": config.batch,
        "max_det": config.max_det, "overlays": overlays, "mcap_out": str(mcap_out) if mcap_out else None,
        "device": config.device, "half": config.half, "resume": resume, **(args or {}),
    })
    return summarise("segment", done=done, writer=writer, predictor=segmenter, weights=weights, config=config,
                     overlay_dir=overlay_dir, mcap_out=mcap_out, semantic_dir=out / SEMANTIC_DIR)


def _log_frame(log, seg, *, index: int) -> None:
    from harvestcli.core.detect.loop import log_image
    from harvestcli.core.render.segmentation import segmentation_annotations

    topic, stamp = log_image(log, seg.frame, index=index)
    log.write(f"{topic.rstrip('/')}/annotations",
              segmentation_annotations(masks=seg.masks, boxes_xyxy=seg.boxes_xyxy, scores=seg.scores,
                                       semantic=seg.semantic, stamp_ns=stamp),
              schema_name="foxglove.ImageAnnotations", stamp_ns=stamp)


__all__ = ["BUNDLED_WEIGHTS_NAME", "run_segment"]
