"""Records passed between stages: frozen dataclasses validated on construction.

Images are (H, W, 3) uint8 RGB; depth is (H, W) float32 metres with 0 (or NaN) for invalid pixels;
stamps are integer nanoseconds.

As in detectron2's `structures/` and supervision's `Detections`, a record depends on no model or file format and
checks its own shapes and types in `__post_init__` (cheap checks only: a bad record fails where it is made, with
a ValueError naming the field, not three stages later). The label formats (`core.io.formats`) convert files to and
from `Dataset`; the stages exchange `Frame`s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CATEGORIES: tuple[dict[str, Any], ...] = (
    {"id": 1, "name": "apple", "supercategory": "fruit"},
    {"id": 2, "name": "branch", "supercategory": "tree"},
)
CATEGORY_IDS = {c["name"]: c["id"] for c in CATEGORIES}

# The largest magnitude a length (metres) or a pixel quantity read from an input file may have: no orchard, robot
# or camera frame comes near a thousand kilometres, and below it squares and products stay far from float overflow
# (1e300 would give numpy's RuntimeWarnings and infinities instead of a message naming the entry).
MAX_MAGNITUDE = 1e6


def sane_number(value: Any) -> bool:
    """A real number (not a bool), finite and within ±MAX_MAGNITUDE."""
    return (isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
            and math.isfinite(value) and abs(value) <= MAX_MAGNITUDE)


def _check_extra(extra: Any, where: str) -> None:
    """`extra` is a mapping (it is read with `in` and `.get` and written out as a JSON object)."""
    if not isinstance(extra, Mapping):
        raise ValueError(f"{where}: extra must be a mapping, got {type(extra).__name__}")


@dataclass(frozen=True, kw_only=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels, with the ROS distortion model and coefficients."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"CameraIntrinsics.{name} must be a finite number, got {value!r}")
            if abs(value) > MAX_MAGNITUDE:
                raise ValueError(f"CameraIntrinsics.{name} is beyond ±{MAX_MAGNITUDE:g} pixels, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"CameraIntrinsics focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraIntrinsics size must be positive integers, got {self.width}x{self.height}")
        if self.width > MAX_MAGNITUDE or self.height > MAX_MAGNITUDE:
            raise ValueError(f"CameraIntrinsics size is beyond {MAX_MAGNITUDE:g} pixels, got {self.width}x{self.height}")
        object.__setattr__(self, "fx", float(self.fx))
        object.__setattr__(self, "fy", float(self.fy))
        object.__setattr__(self, "cx", float(self.cx))
        object.__setattr__(self, "cy", float(self.cy))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))

    @property
    def K(self) -> np.ndarray:  # the conventional name
        """The 3x3 camera matrix, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, *, width: int, height: int) -> CameraIntrinsics:
        """The same camera for an image resized to width x height."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
            width=width, height=height, distortion_model=self.distortion_model, distortion=self.distortion,
        )

    def to_dict(self) -> dict[str, Any]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


@dataclass(frozen=True, kw_only=True, eq=False)
class Frame:
    """One colour image, optionally with aligned depth in metres and the camera's intrinsics."""

    key: str
    stamp_ns: int
    color: np.ndarray
    depth: np.ndarray | None = None
    intrinsics: CameraIntrinsics | None = None
    frame_id: str = ""
    source: str = ""
    topic: str = ""

    def __post_init__(self) -> None:
        if not self.key:
            raise ValueError("Frame.key must not be empty")
        if not isinstance(self.stamp_ns, (int, np.integer)):
            raise ValueError(f"Frame.stamp_ns must be an integer of nanoseconds, got {type(self.stamp_ns).__name__}")
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        c = self.color
        if not isinstance(c, np.ndarray) or c.dtype != np.uint8 or c.ndim != 3 or c.shape[2] != 3:
            shape = getattr(c, "shape", None)
            dtype = getattr(c, "dtype", None)
            raise ValueError(f"Frame.color must be HxWx3 uint8 RGB, got shape {shape} dtype {dtype}")
        if self.depth is not None:
            d = self.depth
            if not isinstance(d, np.ndarray) or d.dtype != np.float32 or d.ndim != 2:
                raise ValueError(
                    f"Frame.depth must be HxW float32 metres, got shape {getattr(d, 'shape', None)} "
                    f"dtype {getattr(d, 'dtype', None)}"
                )
            if d.shape != c.shape[:2]:
                raise ValueError(f"depth {d.shape[1]}x{d.shape[0]} and colour {c.shape[1]}x{c.shape[0]} differ in size")
        if self.intrinsics is not None and (self.intrinsics.width, self.intrinsics.height) != (c.shape[1], c.shape[0]):
            raise ValueError(
                f"intrinsics are for {self.intrinsics.width}x{self.intrinsics.height} "
                f"but the image is {c.shape[1]}x{c.shape[0]}"
            )

    @property
    def width(self) -> int:
        return int(self.color.shape[1])

    @property
    def height(self) -> int:
        return int(self.color.shape[0])

    @property
    def size_wh(self) -> tuple[int, int]:
        return self.width, self.height


# ---------------------------------------------------------------------------------------------------------------
# Datasets (COCO-shaped): the canonical type every label format converts to and from.


@dataclass(frozen=True, kw_only=True)
class ImageEntry:
    """One image of a dataset. `file_name` is the frame key; `extra` carries source/topic/stamp_ns/semantic_file/..."""

    id: int
    file_name: str
    width: int
    height: int
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.file_name:
            raise ValueError("image file_name must not be empty")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image {self.file_name!r} has size {self.width}x{self.height}")
        _check_extra(self.extra, f"image {self.file_name!r}")


@dataclass(frozen=True, kw_only=True)
class Annotation:
    """One object: box `[x, y, w, h]` in pixels, optional score and COCO compressed RLE mask of its visible part."""

    id: int
    image_id: int
    category_id: int
    bbox_xywh: tuple[float, float, float, float]
    score: float | None = None
    rle: Mapping[str, Any] | None = None
    iscrowd: int = 0
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        box = tuple(float(v) for v in self.bbox_xywh)
        if len(box) != 4 or not all(math.isfinite(v) for v in box):
            raise ValueError(f"bbox must be 4 finite numbers [x, y, w, h], got {list(self.bbox_xywh)}")
        if box[2] < 0 or box[3] < 0:
            raise ValueError(f"bbox has negative size {box[2]}x{box[3]}")
        object.__setattr__(self, "bbox_xywh", box)
        if self.score is not None:
            s = float(self.score)
            if not math.isfinite(s):
                raise ValueError(f"score must be a finite number, got {self.score!r}")
            object.__setattr__(self, "score", s)
        if self.rle is not None and not (isinstance(self.rle, Mapping) and "size" in self.rle and "counts" in self.rle):
            raise ValueError("mask must be COCO RLE {'size': [h, w], 'counts': ...}")
        _check_extra(self.extra, f"annotation {self.id!r}")

    @property
    def box_xyxy(self) -> tuple[float, float, float, float]:
        x, y, w, h = self.bbox_xywh
        return x, y, x + w, y + h

    @property
    def area(self) -> float:
        if "area" in self.extra:
            return float(self.extra["area"])
        return self.bbox_xywh[2] * self.bbox_xywh[3]


@dataclass(kw_only=True)
class Dataset:
    """Images, annotations and categories; what every label format converts to and from.

    `root` is the folder that `file_name`s are relative to (the JSON's folder for COCO files).
    """

    images: list[ImageEntry]
    annotations: list[Annotation]
    categories: list[dict[str, Any]] = field(default_factory=lambda: [dict(c) for c in CATEGORIES])
    info: dict[str, Any] = field(default_factory=dict)
    root: Path | None = None

    def __post_init__(self) -> None:
        # lists, not tuples or generators: stages append to them and index them, and a generator would be empty the
        # second time it is read
        for name in ("images", "annotations", "categories"):
            value = getattr(self, name)
            if not isinstance(value, list):
                raise ValueError(f"Dataset.{name} must be a list, got {type(value).__name__}")

    def annotations_by_image(self) -> dict[int, list[Annotation]]:
        out: dict[int, list[Annotation]] = {im.id: [] for im in self.images}
        for ann in self.annotations:
            out.setdefault(ann.image_id, []).append(ann)
        return out

    def image_by_file_name(self) -> dict[str, ImageEntry]:
        return {im.file_name: im for im in self.images}
