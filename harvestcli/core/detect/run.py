"""`harvest detect` as one call: weights → detector → every frame of the SOURCE → DIR/predictions.json, optional
overlays and Foxglove MCAP, DIR/args.yaml, and the summary the command renders.

    summary = run_detect("frames/", out=Path("runs/detect"), config=PredictConfig(), options=SourceOptions())
    summary.annotations, summary.as_dict()  # the --json line

The command has claimed DIR (and --mcap-out) before; progress goes through `progress` (core never prints), notes
about the source (a --color-topic naming a depth topic, ...) through `warn`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harvestcli.core.detect.predictor import PredictConfig
from harvestcli.core.errors import InputError
from harvestcli.core.progress import ProgressFn

if TYPE_CHECKING:
    from harvestcli.core.io.sources import SourceOptions

BUNDLED_WEIGHTS_NAME = "lednet_lwnet.pt"
MCAP_IMAGE_FORMATS = ("jpeg", "png", "raw")


def bundled_weights(name: str = BUNDLED_WEIGHTS_NAME) -> Path:
    """harvestcli/data/NAME: the weights the package ships (absent in a checkout without them)."""
    return Path(__file__).resolve().parents[2] / "data" / name


def weights_or_bundled(weights: Path | None, *, bundled: Path, missing: str) -> Path:
    """`weights` as given, else the bundled file; InputError (`missing` says what to do) when that is absent."""
    if weights is not None:
        return weights
    if not bundled.is_file():
        raise InputError(bundled, missing)
    return bundled


@dataclass(frozen=True)
class PredictSummary:
    """What a detect or segment run did; `as_dict()` is the --json line (keys in this order, the model's
    summary flattened in after `weights`)."""

    command: str
    predictions: str
    images: int  # frames predicted in this run
    skipped: int  # frames an earlier run had done (--resume)
    annotations: int  # instances in the new frames
    total_images: int  # in predictions.json
    total_annotations: int
    weights: str
    model: dict[str, Any]  # `model_summary`
    conf: float
    iou: float
    batch: int
    seconds: float
    images_per_s: float | None
    timings_s: dict[str, float]
    overlays: str | None
    mcap: str | None
    semantic_dir: str | None = None  # segment: DIR/semantic

    def as_dict(self) -> dict[str, Any]:
        head: dict[str, Any] = {"command": self.command, "predictions": self.predictions}
        if self.semantic_dir is not None:
            head["semantic_dir"] = self.semantic_dir
        return {**head, "images": self.images, "skipped": self.skipped, "annotations": self.annotations,
                "total_images": self.total_images, "total_annotations": self.total_annotations,
                "weights": self.weights, **self.model, "conf": self.conf, "iou": self.iou, "batch": self.batch,
                "seconds": self.seconds, "images_per_s": self.images_per_s, "timings_s": self.timings_s,
                "overlays": self.overlays, "mcap": self.mcap}


def summarise(command: str, *, done, writer, predictor, weights: Path, config: PredictConfig,
              overlay_dir: Path | None, mcap_out: Path | None, semantic_dir: Path | None = None) -> PredictSummary:
    """The summary of a finished `predict_frames` loop (`done`)."""
    from harvestcli.core.detect.predictor import model_summary

    n_new, elapsed = done.images, done.seconds
    return PredictSummary(
        command=command, predictions=str(writer.path), images=n_new, skipped=done.skipped, annotations=done.found,
        total_images=done.counts["images"], total_annotations=done.counts["annotations"], weights=str(weights),
        model=model_summary(predictor), conf=config.conf_thr, iou=config.iou_thr, batch=config.batch,
        seconds=round(elapsed, 3), images_per_s=round(n_new / elapsed, 2) if n_new and elapsed > 0 else None,
        timings_s=predictor.timings.as_dict(), overlays=str(overlay_dir) if overlay_dir else None,
        mcap=str(mcap_out) if mcap_out else None, semantic_dir=str(semantic_dir) if semantic_dir else None)


def run_detect(source: str | Path, *, out: Path, config: PredictConfig, options: SourceOptions,
               weights: Path | None = None, bundled: Path | None = None, resume: bool = False, overlays: bool = False,
               mcap_out: Path | None = None, mcap_images: str = "jpeg", args: Mapping[str, Any] | None = None,
               progress: ProgressFn | None = None, warn: Callable[[str], None] | None = None) -> PredictSummary:
    """Detect on every frame of `source` (opened with the SourceOptions `options`) into `out`; `weights` None:
    `bundled` (default: `bundled_weights()`). `args`: the command's other settings (source options, process
    settings), recorded in args.yaml after the run's own."""
    from harvestcli.core.atomic import write_yaml
    from harvestcli.core.detect.loop import predict_frames
    from harvestcli.core.detect.predictor import Detector, model_summary
    from harvestcli.core.detect.writer import PredictionsWriter
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.many import shared
    from harvestcli.core.nn.allocator import retain_freed_memory

    weights = weights_or_bundled(weights, bundled=bundled or bundled_weights(),
                                 missing="the bundled default detector is not installed; pass --weights W "
                                         "(a checkpoint from `harvest train`)")
    src = open_source(source, options)
    for note in src.notes:  # e.g. --color-topic naming a depth topic
        if warn is not None:
            warn(note)
    retain_freed_memory()  # frame after frame the same buffers: keep them mapped
    detector = shared(("detect", str(weights), repr(config)), lambda: Detector.load(weights, config=config))
    tile = config.tile
    settings = {"source": str(Path(source).resolve()), "weights": str(Path(weights).resolve()),
                "conf": config.conf_thr, "iou": config.iou_thr, "imgsz": detector.imgsz, "half": config.half,
                "max_det": config.max_det, "tile": tile, "tile_overlap": config.tile_overlap if tile else None}
    writer = PredictionsWriter(out, settings=settings, resume=resume, image_dir=src.image_dir)
    overlay_dir = out / "overlays" if overlays else None
    names = {int(c): n for c, n in zip(detector.category_ids, detector.model_config.category_names)}

    def draw(det):
        from harvestcli.core.render import draw_detections

        labels = [names.get(int(c), str(c)) for c in det.category_ids] if len(names) > 1 else None
        return draw_detections(det.frame.color, det.boxes_xyxy, det.scores, labels=labels)

    done = predict_frames(
        detector.stream(src.frames(), skip=writer.previous if resume else None), writer=writer,
        total=src.count_hint(), stage="detect", progress=progress,
        info={"description": "harvest detect", "model": model_summary(detector)}, overlay_dir=overlay_dir,
        draw=draw, mcap_out=mcap_out,
        log_frame=lambda log, det, index: _log_frame(log, det, index=index, image_format=mcap_images))
    # written with the outputs, so it describes the run that made them (a run failing on bad input leaves the
    # earlier run's args.yaml beside the earlier run's predictions)
    write_yaml(out / "args.yaml", {
        "command": "detect", "source": str(source), "out": str(out), "weights": str(weights),
        "conf": config.conf_thr, "iou": config.iou_thr, "imgsz": detector.imgsz, "batch": config.batch,
        "max_det": config.max_det, "tile": tile, "tile_overlap": config.tile_overlap, "overlays": overlays,
        "mcap_out": str(mcap_out) if mcap_out else None, "mcap_images": mcap_images, "device": config.device,
        "half": config.half, "resume": resume, **(args or {}),
    })
    return summarise("detect", done=done, writer=writer, predictor=detector, weights=weights, config=config,
                     overlay_dir=overlay_dir, mcap_out=mcap_out)


def _log_frame(log, det, *, index: int, image_format: str) -> None:
    from harvestcli.core.detect.loop import log_image
    from harvestcli.core.io.writers import foxglove as fx

    topic, stamp = log_image(log, det.frame, index=index, image_format=image_format)
    log.write(f"{topic.rstrip('/')}/annotations", fx.detection_annotations(det.boxes_xyxy, det.scores, stamp_ns=stamp),
              schema_name="foxglove.ImageAnnotations", stamp_ns=stamp)


__all__ = ["BUNDLED_WEIGHTS_NAME", "MCAP_IMAGE_FORMATS", "PredictSummary", "bundled_weights", "run_detect",
           "summarise", "weights_or_bundled"]
