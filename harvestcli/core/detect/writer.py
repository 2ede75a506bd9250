"""The detections file `harvest detect` writes: DIR/predictions.json in COCO dataset form, kept resumable.

`PredictionsWriter` appends every finished frame to `predictions.part.jsonl` (flushed), and `finish()` writes
`predictions.json` atomically and removes the part file; `resume=True` skips the frames either file already
holds, after checking (`core.runs.check_same_settings`) that they were made with the settings asked for now.
`segment.writer.SegmentationWriter` extends it with masks and semantic PNGs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.detect.predictor import FrameDetections
from harvestcli.core.errors import InputError
from harvestcli.core.records import CATEGORIES, Frame
from harvestcli.core.runs import check_same_settings

PREDICTIONS_NAME = "predictions.json"
PART_NAME = "predictions.part.jsonl"
# the settings a resumed run must share with the run it continues (max_det, tile_overlap may change)
RESUME_KEYS = ("source", "weights", "conf", "iou", "imgsz", "half", "tile")


def image_record(frame: Frame) -> dict[str, Any]:
    """The COCO image entry of a frame (without id): file_name = the frame key; recordings add source, topic,
    stamp_ns."""
    rec: dict[str, Any] = {"file_name": frame.key, "width": frame.width, "height": frame.height}
    if frame.topic:
        rec.update({"source": frame.source, "topic": frame.topic, "stamp_ns": int(frame.stamp_ns)})
    return rec


def detections_rows(det: FrameDetections) -> list[list[float]]:
    """[[x, y, w, h, score, category_id], ...] rounded to 0.01 px and 1e-5."""
    if not len(det):
        return []
    b = det.boxes_xyxy.astype(np.float64)
    xywh = np.round(np.concatenate([b[:, :2], b[:, 2:] - b[:, :2]], 1), 2)
    scores = np.round(det.scores.astype(np.float64), 5)
    return [[*map(float, r), float(s), int(c)] for r, s, c in zip(xywh, scores, det.category_ids)]


def rows_arrays(rows: list[list[Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stored rows [[x, y, w, h, score, category_id, ...], ...] -> (boxes (N, 4) xyxy float32, scores (N,)
    float32, category ids (N,) int64): what `detections_rows` wrote, back as arrays."""
    d = np.asarray([r[:6] for r in rows], np.float64).reshape(-1, 6)
    boxes = np.concatenate([d[:, :2], d[:, :2] + d[:, 2:4]], 1).astype(np.float32)
    return boxes, d[:, 4].astype(np.float32), d[:, 5].astype(np.int64)


@dataclass
class _Done:
    image: dict[str, Any]
    dets: list[list[float]]


@dataclass
class PredictionsWriter:
    """Writes DIR/predictions.json through a JSON-lines part file, so an interrupted run loses at most the
    frame in flight and `resume=True` continues it."""

    out_dir: Path
    settings: dict[str, Any]
    resume: bool = False
    records: list[_Done] = field(default_factory=list)
    image_dir: Path | None = None  # the source's image folder (`Source.image_dir`), recorded as info.image_root

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.out_dir / PREDICTIONS_NAME
        self.part = self.out_dir / PART_NAME
        self.done: set[str] = set()
        self._by_key: dict[str, _Done] = {}
        self.resumed = 0
        if self.resume:
            self._load_previous()
        else:
            self.part.unlink(missing_ok=True)
        with open(self.part, "w", encoding="utf-8") as fh:
            fh.write(json.dumps({"settings": self.settings}, sort_keys=True) + "\n")
            for rec in self.records:
                fh.write(json.dumps({"image": rec.image, "dets": rec.dets}) + "\n")
        self._fh = open(self.part, "a", encoding="utf-8")  # noqa: SIM115 - closed in finish()/close()
        self.resumed = len(self.records)

    def _add_loaded(self, image: dict[str, Any], dets: list[list[float]]) -> None:
        key = image["file_name"]
        if key in self.done:
            return
        self.done.add(key)
        self.records.append(_Done(image=image, dets=dets))
        self._by_key[key] = self.records[-1]

    @staticmethod
    def _det_row(ann: Any) -> list[Any]:
        """One stored detection as the part file holds it: [x, y, w, h, score, category_id]."""
        return [*ann.bbox_xywh, float(ann.score if ann.score is not None else 1.0), ann.category_id]

    def _load_previous(self) -> None:
        if self.path.is_file():
            from harvestcli.core.io.formats.coco import load_coco

            ds = load_coco(self.path)
            info = ds.info.get("info")
            check_same_settings(info.get("settings") if isinstance(info, dict) else None, self.settings,
                                where=self.path, keys=RESUME_KEYS)
            by_image = ds.annotations_by_image()
            for im in ds.images:
                image = {"file_name": im.file_name, "width": im.width, "height": im.height, **dict(im.extra)}
                self._add_loaded(image, [self._det_row(a) for a in by_image.get(im.id, [])])
        if self.part.is_file():
            with open(self.part, encoding="utf-8") as fh:
                lines = fh.read().splitlines()
            for n, line in enumerate(lines):
                try:
                    obj = json.loads(line)
                except ValueError:
                    if n == len(lines) - 1:
                        break  # the line being written when the run stopped
                    raise InputError(self.part, f"line {n + 1}: not JSON; delete the file to start afresh") from None
                if "settings" in obj:
                    check_same_settings(obj["settings"], self.settings, where=self.part, keys=RESUME_KEYS)
                elif isinstance(obj.get("image"), dict) and isinstance(obj.get("dets"), list):
                    self._add_loaded(obj["image"], obj["dets"])
                else:
                    raise InputError(self.part, f"line {n + 1}: expected {{image, dets}}; delete the file to start afresh")

    def previous(self, frame: Frame) -> FrameDetections | None:
        """The detections an earlier run stored for this frame (None when it is still to do)."""
        if frame.key not in self.done:
            return None
        boxes, scores, category_ids = rows_arrays(self._by_key[frame.key].dets)
        return FrameDetections(frame=frame, boxes_xyxy=boxes, scores=scores, category_ids=category_ids)

    def add(self, det: FrameDetections) -> None:
        self._store(image_record(det.frame), detections_rows(det))

    def _store(self, image: dict[str, Any], rows: list[list[Any]], *, replace: bool = False) -> None:
        """Keep a finished frame and append it to the part file (flushed); `replace`: a frame done again on
        resume takes its earlier record's place."""
        key = image["file_name"]
        if replace and key in self._by_key:
            self.records.remove(self._by_key[key])
        self.done.add(key)
        self.records.append(_Done(image=image, dets=rows))
        self._by_key[key] = self.records[-1]
        self._fh.write(json.dumps({"image": image, "dets": rows}) + "\n")
        self._fh.flush()

    def _annotation(self, row: list[Any], *, ann_id: int, image_id: int) -> dict[str, Any]:
        """The COCO annotation of one stored row [x, y, w, h, score, category_id, ...]."""
        x, y, w, h, score, cat = row[:6]
        return {"id": ann_id, "image_id": image_id, "category_id": int(cat), "bbox": [x, y, w, h],
                "area": round(w * h, 4), "iscrowd": 0, "score": score}

    def dataset_dict(self, *, info: dict[str, Any] | None = None) -> dict[str, Any]:
        images, annotations = [], []
        for i, rec in enumerate(self.records, 1):
            images.append({"id": i, **rec.image})
            for row in rec.dets:
                annotations.append(self._annotation(row, ann_id=len(annotations) + 1, image_id=i))
        from harvestcli.core.io.formats.coco import with_image_root

        data = {"info": {**(info or {}), "settings": self.settings}, "images": images, "annotations": annotations,
                "categories": [dict(c) for c in CATEGORIES]}
        return with_image_root(data, self.image_dir, self.path)  # file_name = the frame key, found from there

    def finish(self, *, info: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write predictions.json atomically, remove the part file; returns counts."""
        from harvestcli.core.atomic import write_json

        data = self.dataset_dict(info=info)
        write_json(self.path, data)
        self.close()
        self.part.unlink(missing_ok=True)
        return {"images": len(data["images"]), "annotations": len(data["annotations"])}

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


__all__ = ["PART_NAME", "PREDICTIONS_NAME", "PredictionsWriter", "detections_rows", "image_record", "rows_arrays"]
