"""The detect stage (`harvest detect`): apple boxes on every frame of a SOURCE → DIR/predictions.json.

Start at `run.run_detect` (what the command calls). The parts:
- `predictor`: `PredictConfig`, the validated `Detections`/`FrameDetections` records, `Detector` (letterbox,
  batch, forward, decode + NMS, streaming with read-ahead);
- `tiling`: frames larger than `--tile` cut into overlapping windows and merged;
- `batching`: batches of one input shape, the read-ahead thread;
- `writer`: `PredictionsWriter`, the resumable COCO predictions file;
- `loop`: `predict_frames`, the frame loop detect and segment share (writer, overlays, Foxglove MCAP);
- `onnx_export`: `harvest export`.
The segment stage (`core.segment`) extends `Detector` and `PredictionsWriter`.

Importing the package is light (numpy); torch loads when a model does.
"""

from harvestcli.core.detect.predictor import (
    DEFAULT_IMGSZ,
    Detections,
    Detector,
    FrameDetections,
    PredictConfig,
    Timings,
    checkpoint_imgsz,
    model_summary,
)
from harvestcli.core.detect.writer import PredictionsWriter, detections_rows, image_record

__all__ = ["DEFAULT_IMGSZ", "Detections", "Detector", "FrameDetections", "PredictConfig", "PredictionsWriter",
           "Timings", "checkpoint_imgsz", "detections_rows", "image_record", "model_summary"]
