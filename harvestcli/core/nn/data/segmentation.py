"""Training data for DaSNet: samples whose label kinds differ, DaSNet-v2's augmentation applied to image, instance
masks and semantic map alike, and batches that say per sample / per object which labels exist.

Label kinds per sample: boxes always (an image without annotations is a frame without apples); instance masks
for the annotations that carry an RLE `segmentation` (synthetic frames); a semantic map when the image entry
lists a `semantic_file` (0 background, 1 apple, 2 branch; 255 ignore). Real tiles (boxes only) train the
detection terms and nothing else.

Determinism as `nn.data`: every random choice for sample `index` in epoch `epoch` comes from
`numpy.random.default_rng([seed, epoch, index])`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from harvestcli.core.errors import InputError
from harvestcli.core.nn.data.detection import PAD_VALUE, SeededDataset, letterbox_params, read_rgb, resolve_image_path
from harvestcli.core.records import Dataset

IGNORE = 255


@dataclass(frozen=True, kw_only=True)
class SegSample:
    """One training image: boxes xyxy (N, 4) float32 image pixels, classes (N,) 0-based, per box its COCO RLE or
    None, and the semantic PNG (None when the image has none)."""

    path: Path
    boxes: np.ndarray
    classes: np.ndarray
    rles: tuple[Mapping[str, Any] | None, ...]
    semantic_path: Path | None = None
    image_id: int = 0
    width: int = 0
    height: int = 0

    @property
    def has_masks(self) -> bool:
        return any(r is not None for r in self.rles)


@dataclass(kw_only=True)
class SegAugmentConfig:
    """SPEC §4 (DaSNet-v2): random crop at scale 50-150 %, horizontal flip, rotation ±10°, HSV brightness and
    saturation 0.5-1.5."""

    scale_min: float = 0.5
    scale_max: float = 1.5
    flip_p: float = 0.5
    rotate_deg: float = 10.0
    rotate_p: float = 0.5
    value: tuple[float, float] = (0.5, 1.5)
    saturation: tuple[float, float] = (0.5, 1.5)
    min_visible: float = 0.4  # an object cut by the crop is kept when this share of its pixels (box) remains
    min_size: float = 2.0  # pixels


def seg_samples_from_dataset(ds: Dataset, *, category_ids: Sequence[int]) -> list[SegSample]:
    """Samples of `ds` (annotations of other categories and crowd regions left out); `semantic_file` resolves
    against the dataset's root."""
    cls_of = {int(c): i for i, c in enumerate(category_ids)}
    root = ds.root or Path(".")
    by_img = ds.annotations_by_image()
    out = []
    for im in ds.images:
        boxes, classes, rles = [], [], []
        for a in by_img.get(im.id, []):
            if a.iscrowd or a.category_id not in cls_of:
                continue
            x, y, w, h = a.bbox_xywh
            if w <= 0 or h <= 0:
                continue
            boxes.append((x, y, x + w, y + h))
            classes.append(cls_of[a.category_id])
            rles.append(dict(a.rle) if a.rle is not None else None)
        sem = im.extra.get("semantic_file")
        out.append(SegSample(path=resolve_image_path(root, im.file_name),
                             boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
                             classes=np.asarray(classes, np.int64), rles=tuple(rles),
                             semantic_path=(Path(root) / sem) if isinstance(sem, str) and sem else None,
                             image_id=im.id, width=im.width, height=im.height))
    return out


def read_semantic(path: Path, *, size_hw: tuple[int, int]) -> np.ndarray:
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(path, "cannot read semantic mask (listed as 'semantic_file')")
    if m.ndim != 2 or m.shape != tuple(size_hw):
        raise InputError(path, f"semantic mask must be single-channel {size_hw[1]}x{size_hw[0]}, got shape {m.shape}")
    return m.astype(np.uint8)


def instance_map(sample: SegSample) -> np.ndarray:
    """(H, W) int32: k + 1 where object k's mask is (visible masks do not overlap; later ones win), else 0."""
    from harvestcli.core.io.formats.coco import mask_from_rle

    h, w = sample.height, sample.width
    out = np.zeros((h, w), np.int32)
    for k, rle in enumerate(sample.rles):
        if rle is None:
            continue
        m = mask_from_rle(rle)
        if m.shape != (h, w):
            raise InputError(sample.path, f"mask of object {k} is {m.shape[1]}x{m.shape[0]}, the image {w}x{h}")
        out[m] = k + 1
    return out


def _affine(h: int, w: int, *, rng: np.random.Generator, imgsz: int, aug: SegAugmentConfig | None) -> np.ndarray:
    """3x3 map from image pixel coordinates to the training crop's (pixel centres: x_out + 0.5 = A (x_in + 0.5))."""
    if aug is None:
        k, px, py = letterbox_params(h, w, size_hw=(imgsz, imgsz))
        return np.array([[k, 0.0, px], [0.0, k, py], [0.0, 0.0, 1.0]])
    s = rng.uniform(aug.scale_min, aug.scale_max)
    win = imgsz / s  # window side in image pixels
    x0 = rng.uniform(min(0.0, w - win), max(0.0, w - win))
    y0 = rng.uniform(min(0.0, h - win), max(0.0, h - win))
    a = np.array([[s, 0.0, -x0 * s], [0.0, s, -y0 * s], [0.0, 0.0, 1.0]])
    if rng.random() < aug.rotate_p:
        import cv2

        angle = rng.uniform(-aug.rotate_deg, aug.rotate_deg)
        a = np.vstack([cv2.getRotationMatrix2D((imgsz / 2, imgsz / 2), angle, 1.0), [0, 0, 1]]) @ a
    if rng.random() < aug.flip_p:
        a = np.array([[-1.0, 0, imgsz], [0, 1, 0], [0, 0, 1]]) @ a
    return a


def _hsv_jitter(image: np.ndarray, *, rng: np.random.Generator, aug: SegAugmentConfig) -> np.ndarray:
    import cv2

    v = rng.uniform(*aug.value)
    s = rng.uniform(*aug.saturation)
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 1] *= s
    hsv[..., 2] *= v
    return cv2.cvtColor(np.clip(hsv + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)


def transform_boxes(boxes: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Boxes under an affine map: centre mapped, size = bounding box of the box's inscribed ellipse turned by the
    map's rotation (tight for round fruit)."""
    if not len(boxes):
        return boxes.reshape(-1, 4)
    c = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, np.ones(len(boxes))], 1)
    cn = c @ a[:2].T
    m = a[:2, :2]
    sx, sy = np.hypot(m[0, 0], m[1, 0]), np.hypot(m[0, 1], m[1, 1])
    t = math.atan2(m[1, 0], m[0, 0])
    ha, hb = (boxes[:, 2] - boxes[:, 0]) / 2 * sx, (boxes[:, 3] - boxes[:, 1]) / 2 * sy
    hw = np.sqrt((ha * math.cos(t)) ** 2 + (hb * math.sin(t)) ** 2)
    hh = np.sqrt((ha * math.sin(t)) ** 2 + (hb * math.cos(t)) ** 2)
    return np.stack([cn[:, 0] - hw, cn[:, 1] - hh, cn[:, 0] + hw, cn[:, 1] + hh], 1)


def make_training_example(sample: SegSample, *, imgsz: int, mask_size: int, rng: np.random.Generator,
                          aug: SegAugmentConfig | None) -> dict[str, np.ndarray]:
    """One (imgsz x imgsz) training example: image, targets (n, 5) [class, x1, y1, x2, y2], box-relative mask
    targets (n, m, m), mask_valid (n,), semantic (imgsz, imgsz) uint8 (255 = no label / padding), has_semantic."""
    import cv2

    from harvestcli.core.nn.modeling.mask_head import box_mask_targets

    img = read_rgb(sample.path)
    h, w = img.shape[:2]
    a = _affine(h, w, rng=rng, imgsz=imgsz, aug=aug)
    m = a[:2].copy()
    m[:, 2] += m[:, :2] @ np.array([0.5, 0.5]) - 0.5
    size = (imgsz, imgsz)
    out_img = cv2.warpAffine(img, m, size, flags=cv2.INTER_LINEAR, borderValue=(PAD_VALUE,) * 3)
    if aug is not None:
        out_img = _hsv_jitter(out_img, rng=rng, aug=aug)
    has_sem = sample.semantic_path is not None
    if has_sem:
        sem = read_semantic(sample.semantic_path, size_hw=(h, w))
        out_sem = cv2.warpAffine(sem, m, size, flags=cv2.INTER_NEAREST, borderValue=IGNORE)
    else:
        out_sem = np.full(size, IGNORE, np.uint8)
    n = len(sample.boxes)
    boxes = transform_boxes(sample.boxes.astype(np.float64), a)
    area0 = np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1e-9) if n else np.zeros(0)
    boxes = np.clip(boxes, 0, imgsz)
    keep = np.ones(n, bool)
    valid = np.array([r is not None for r in sample.rles], bool)
    inst_masks = np.zeros((n, imgsz, imgsz), bool)
    if valid.any():
        ids = cv2.warpAffine(instance_map(sample), m, size, flags=cv2.INTER_NEAREST, borderValue=0)
        for k in np.flatnonzero(valid):
            mk = ids == k + 1
            ys, xs = np.nonzero(mk)
            if len(xs) == 0:
                keep[k] = False
                continue
            inst_masks[k] = mk
            boxes[k] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)  # the mask's box, as the ground truth's
    bw, bh = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    keep &= (bw >= (aug.min_size if aug else 1.0)) & (bh >= (aug.min_size if aug else 1.0))
    if aug is not None and n:
        keep &= (bw * bh >= aug.min_visible * area0) | valid  # masked objects: the mask decides (kept if seen)
    idx = np.flatnonzero(keep)
    boxes, classes = boxes[idx].astype(np.float32), sample.classes[idx]
    mvalid = valid[idx]
    targets_m = np.zeros((len(idx), mask_size, mask_size), np.float32)
    if mvalid.any():
        sel = np.flatnonzero(mvalid)
        targets_m[sel] = box_mask_targets(inst_masks[idx[sel]], boxes[sel], size=mask_size)
    targets = (np.concatenate([classes[:, None].astype(np.float32), boxes], 1) if len(idx)
               else np.zeros((0, 5), np.float32))
    return {"image": out_img, "targets": targets, "masks": targets_m, "mask_valid": mvalid,
            "semantic": out_sem, "has_semantic": np.bool_(has_sem)}


class SegTrainDataset(SeededDataset):
    """Augmented DaSNet training examples (`augment_images=False`: letterboxed as in validation)."""

    def __init__(self, samples: list[SegSample], *, imgsz: int, seed: int, mask_size: int = 28,
                 aug: SegAugmentConfig | None = None, augment_images: bool = True) -> None:
        super().__init__(samples, imgsz=imgsz, seed=seed, augment_images=augment_images)
        self.mask_size = mask_size
        self.aug = aug or SegAugmentConfig()

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        return make_training_example(self.samples[index], imgsz=self.imgsz, mask_size=self.mask_size,
                                     rng=self.rng(index), aug=self.aug if self.augment_images else None)


def seg_collate(batch: list[dict[str, np.ndarray]]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Images (B, 3, S, S) uint8 and the labels: targets (M, 6) [image, class, x1, y1, x2, y2], masks (M, m, m),
    mask_valid (M,) bool, semantic (B, S, S) int64 (255 ignore), has_semantic (B,) bool."""
    images = torch.stack([torch.from_numpy(np.ascontiguousarray(b["image"].transpose(2, 0, 1))) for b in batch])
    ts = [torch.cat([torch.full((len(b["targets"]), 1), float(i)), torch.from_numpy(b["targets"])], 1)
          for i, b in enumerate(batch)]
    m = batch[0]["masks"].shape[-1] if batch else 28
    labels = {
        "targets": torch.cat(ts) if ts else torch.zeros((0, 6)),
        "masks": torch.from_numpy(np.concatenate([b["masks"] for b in batch]).reshape(-1, m, m)),
        "mask_valid": torch.from_numpy(np.concatenate([b["mask_valid"] for b in batch]).astype(bool)),
        "semantic": torch.from_numpy(np.stack([b["semantic"] for b in batch])).long(),
        "has_semantic": torch.tensor([bool(b["has_semantic"]) for b in batch]),
    }
    return images, labels
