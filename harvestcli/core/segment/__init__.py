"""The segment stage (`harvest segment`): apple boxes, instance masks and the branch/apple semantic map on every
frame of a SOURCE → DIR/predictions.json (COCO with RLE masks) and DIR/semantic/*.png.

Start at `run.run_segment` (what the command calls). The parts:
- `predictor`: `Segmenter` (the detect stage's `Detector` with DaSNet's forward and decoding), the validated
  `Segmentation`/`FrameSegmentation` records;
- `decode`: DaSNet outputs → boxes, masks, semantic map (`decode_network` torch, `decode_host` numpy);
- `rle`: masks → COCO RLE, fast;
- `writer`: `SegmentationWriter` (the detect writer plus masks and semantic PNGs).
The frame loop is the detect stage's (`core.detect.loop`).

Importing the package is light (numpy); torch loads when a model does.
"""

from harvestcli.core.segment.decode import decode_outputs
from harvestcli.core.segment.predictor import FrameSegmentation, Segmentation, Segmenter
from harvestcli.core.segment.rle import rles_from_masks
from harvestcli.core.segment.writer import SegmentationWriter, semantic_name

__all__ = ["FrameSegmentation", "Segmentation", "Segmenter", "SegmentationWriter", "decode_outputs",
           "rles_from_masks", "semantic_name"]
