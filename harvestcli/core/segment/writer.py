"""The segmentation file `harvest segment` writes: `SegmentationWriter` extends the detect stage's
`PredictionsWriter`: annotations carry a COCO RLE `segmentation`, image entries a `semantic_file` (relative to the
predictions file's folder) written to DIR/semantic/NAME.png (0 background, 1 apple, 2 branch); resumable the same
way (part file; a frame whose PNG is missing is done again)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.detect.writer import PredictionsWriter, _Done, detections_rows, image_record, rows_arrays
from harvestcli.core.names import FrameNames
from harvestcli.core.records import Frame
from harvestcli.core.segment.predictor import FrameSegmentation
from harvestcli.core.segment.rle import rles_from_masks

SEMANTIC_DIR = "semantic"


def semantic_name(key: str, names: FrameNames | None = None) -> str:
    """DIR-relative path of a frame's semantic PNG: 'semantic/' + the key made file-safe (unique among `names`'
    frames, core/names.py) + '.png'."""
    return f"{SEMANTIC_DIR}/{(names or FrameNames()).stem(key)}.png"


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    from harvestcli.core.atomic import write_bytes

    ok, buf = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover
        raise ValueError("OpenCV could not encode the semantic mask")
    write_bytes(path, buf.tobytes())


class SegmentationWriter(PredictionsWriter):
    """DIR/predictions.json with RLE masks and `semantic_file`s, DIR/semantic/*.png; resumable."""

    @staticmethod
    def _det_row(ann: Any) -> list[Any]:
        """[x, y, w, h, score, category_id, rle or None]: the detection row plus its mask."""
        return [*PredictionsWriter._det_row(ann), dict(ann.rle) if ann.rle is not None else None]

    def _semantic_names(self) -> FrameNames:
        """The frames' semantic PNG stems, those of an earlier run (resume) reserved first."""
        if getattr(self, "_names", None) is None:
            self._names = FrameNames()
            for rec in self.records:
                rel = rec.image.get("semantic_file")
                if isinstance(rel, str) and rel.startswith(f"{SEMANTIC_DIR}/") and rel.endswith(".png"):
                    self._names.reserve(rec.image["file_name"], rel[len(SEMANTIC_DIR) + 1:-4])
        return self._names

    def _semantic_ok(self, rec: _Done) -> bool:
        rel = rec.image.get("semantic_file")
        return isinstance(rel, str) and (self.out_dir / rel).is_file()

    def previous(self, frame: Frame) -> FrameSegmentation | None:
        from harvestcli.core.io.formats.coco import mask_from_rle

        if frame.key not in self.done:
            return None
        rec = self._by_key[frame.key]
        if not self._semantic_ok(rec):  # do the frame again
            self.done.discard(frame.key)
            self.records.remove(rec)
            del self._by_key[frame.key]
            return None
        import cv2

        rows = rec.dets
        boxes, scores, category_ids = rows_arrays(rows)
        masks = np.zeros((len(rows), frame.height, frame.width), bool)
        for i, r in enumerate(rows):
            if len(r) > 6 and r[6] is not None:
                masks[i] = mask_from_rle(r[6])
        sem = cv2.imread(str(self.out_dir / rec.image["semantic_file"]), cv2.IMREAD_UNCHANGED)
        return FrameSegmentation(frame=frame, boxes_xyxy=boxes, scores=scores, category_ids=category_ids,
                                 masks=masks, semantic=sem)

    def add(self, det: FrameSegmentation) -> None:  # type: ignore[override]
        image = image_record(det.frame)
        rel = semantic_name(det.frame.key, self._semantic_names())
        _write_png(self.out_dir / rel, det.semantic)
        image["semantic_file"] = rel
        rles = det.rles if det.rles is not None else rles_from_masks(det.masks)
        rows = [row + [rle] for row, rle in zip(detections_rows(det), rles)]
        self._store(image, rows, replace=True)  # a frame re-done on resume replaces its record

    def _annotation(self, row: list[Any], *, ann_id: int, image_id: int) -> dict[str, Any]:
        from harvestcli.core.io.formats.coco import rle_area

        ann = super()._annotation(row, ann_id=ann_id, image_id=image_id)
        if len(row) > 6 and row[6] is not None:
            ann["segmentation"] = row[6]
            ann["area"] = rle_area(row[6])
        return ann


__all__ = ["SEMANTIC_DIR", "SegmentationWriter", "semantic_name"]
