"""build-octree's inputs beside the frames: the predictions' masks per frame key, and fruits.json's spheres.

fruits.json is validated by the one fruits.json reader, `planning.inputs.fruits_from_doc` (plan's input, the
stricter of the two readers there were; build-octree keeps its ok fruits' centres and radii as clearance
spheres). The file itself is read as before (`formats.coco.read_json`), so its read errors read as they did.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.octree.workspace.points import FruitSphere


def match_key(key: str, table: Mapping[str, Any]) -> Any:
    """Exact key, else the one entry whose key ends with '/' + key or that key ends with (folder vs COCO keys)."""
    if key in table:
        return table[key]
    hits = [k for k in table if k.endswith("/" + key) or key.endswith("/" + k)]
    return table[hits[0]] if len(hits) == 1 else None


@dataclass(kw_only=True)
class PredictionEntry:
    key: str
    width: int
    height: int
    apples: list[tuple[int, dict]]  # (annotation id, RLE)
    semantic_path: Path | None


class Predictions:
    """A predictions (or ground-truth) COCO file: apple masks and semantic PNG per frame key."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from harvestcli.core.io.formats.coco import load_coco

        self.path = Path(path)
        ds = load_coco(self.path)
        by_image = ds.annotations_by_image()
        self.entries: dict[str, PredictionEntry] = {}
        for im in ds.images:
            apples = [(a.id, dict(a.rle)) for a in by_image.get(im.id, []) if a.category_id == 1 and a.rle]
            sem = im.extra.get("semantic_file")
            sem_path = (self.path.parent / sem) if isinstance(sem, str) and sem else None
            self.entries[im.file_name] = PredictionEntry(key=im.file_name, width=im.width, height=im.height,
                                                         apples=apples, semantic_path=sem_path)

    def get(self, key: str) -> PredictionEntry | None:
        return match_key(key, self.entries)

    def masks(self, entry: PredictionEntry) -> tuple[list[tuple[int, np.ndarray]], np.ndarray | None]:
        """Decoded apple masks [(annotation id, (H, W) bool)] and the semantic mask (H, W) uint8 or None."""
        from harvestcli.core.io.formats.coco import mask_from_rle

        apples = []
        for ann_id, rle in entry.apples:
            try:
                apples.append((ann_id, mask_from_rle(rle)))
            except Exception as err:  # noqa: BLE001 - pycocotools raises assorted errors on bad RLE
                raise InputError(self.path, f"annotation {ann_id}: cannot decode its mask: {err}") from None
        semantic = None
        if entry.semantic_path is not None:
            import cv2

            if not entry.semantic_path.is_file():
                raise InputError(entry.semantic_path, f"semantic mask of {entry.key!r} listed in {self.path} "
                                                      "does not exist")
            semantic = cv2.imread(str(entry.semantic_path), cv2.IMREAD_UNCHANGED)
            if semantic is None or semantic.ndim != 2:
                raise InputError(entry.semantic_path, "not a single-channel semantic PNG (0 background, 1 apple, "
                                                      "2 branch)")
        return apples, semantic


def load_fruits(path: str | os.PathLike[str]) -> dict[str, list[FruitSphere]]:
    """fruits.json (SPEC §2) → {frame key: [FruitSphere]} of the fruits with status ok, camera frame."""
    from harvestcli.core.io.formats.coco import read_json

    p = Path(path)
    return spheres_from_doc(read_json(p), path=p)


def spheres_from_doc(data: Any, *, path: Path | None = None) -> dict[str, list[FruitSphere]]:
    """A fruits.json document (SPEC §2, already parsed) → {frame key: [FruitSphere]} of its ok fruits."""
    from harvestcli.core.planning.inputs import fruits_from_doc

    return spheres_from_frames(fruits_from_doc(data, path=path))


def spheres_from_frames(frames: Iterable[Any]) -> dict[str, list[FruitSphere]]:
    """`planning.inputs.FruitFrame`s → {frame key: [FruitSphere]} of their ok fruits (centre as fruits.json gives it)."""
    out: dict[str, list[FruitSphere]] = {}
    for fr in frames:
        spheres = out.setdefault(fr.key, [])
        for t in fr.targets:
            if t.status == "ok":
                spheres.append(FruitSphere(id=int(t.fruit_id), key=fr.key, center_m=np.asarray(t.center_m, np.float64),
                                           radius_m=float(t.radius_m), annotation_id=t.annotation_id, source="fruits"))
    return out


__all__ = ["PredictionEntry", "Predictions", "load_fruits", "match_key", "spheres_from_doc", "spheres_from_frames"]
