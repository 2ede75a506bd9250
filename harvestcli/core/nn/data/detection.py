"""Training data: samples from any label dataset, the thesis's augmentation, letterboxing, batching.

Determinism: every random choice for sample `index` in epoch `epoch` comes from
`numpy.random.default_rng([seed, epoch, index])`, and the epoch's order from a generator seeded by
(seed, epoch), so a run is reproducible whatever the worker count and resumes exactly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from harvestcli.core.errors import InputError
from harvestcli.core.records import Dataset

PAD_VALUE = 114


@dataclass(frozen=True, kw_only=True)
class Sample:
    """One training image: its file, boxes xyxy (N, 4) float32 in image pixels, classes (N,) int64 0-based."""

    path: Path
    boxes: np.ndarray
    classes: np.ndarray
    image_id: int = 0
    width: int = 0
    height: int = 0


@dataclass(kw_only=True)
class AugmentConfig:
    """SPEC §4 (LedNet): scale-amplifying crop, colour jitter, rotation, flip."""

    crop_p: float = 0.5  # crop a patch and resize it to the training size ...
    crop_repeat_p: float = 0.5  # ... and again on the result
    crop_min: int = 160
    crop_max: int = 480
    brightness: float = 0.3  # factor in [1 - b, 1 + b]
    contrast: float = 0.3
    saturation: float = 0.5
    rotate_p: float = 0.5
    rotate_deg: float = 10.0
    flip_p: float = 0.5  # horizontal
    min_visible: float = 0.4  # a box cut by the crop is kept when this fraction of it remains
    min_size: float = 2.0  # pixels, after resizing
    mosaic_p: float = 0.0  # a training image is a mosaic of 4 (this one and 3 drawn) with this probability ...
    mosaic_epochs: int | None = None  # ... in epochs below this index (None: every epoch)
    mosaic_scale: float = 0.5  # the mosaic's zoom: g in [1 - s, 1 + s] times the letterbox scale


def image_group(entry_extra: dict[str, Any], file_name: str) -> str:
    """The photo an image belongs to (`photo` field of tiles), else its file stem."""
    photo = entry_extra.get("photo")
    return str(photo) if photo else Path(file_name).stem


def split_by_photo(ds: Dataset, *, fractions: dict[str, float], seed: int) -> dict[str, Dataset]:
    """Split `ds` into named parts by whole photos (tiles of one photo never straddle parts).

    Photos are shuffled with `seed` and dealt out in the order of `fractions` (rounded; the last part takes
    the rest). Every part keeps the original image ids and file names; `root` is preserved.
    """
    groups = sorted({image_group(dict(im.extra), im.file_name) for im in ds.images})
    rng = np.random.default_rng(seed)
    order = [groups[i] for i in rng.permutation(len(groups))]
    names = list(fractions)
    total = sum(fractions.values())
    bounds, acc = [], 0.0
    for n in names[:-1]:
        acc += fractions[n] / total
        bounds.append(int(round(acc * len(order))))
    bounds.append(len(order))
    part_of: dict[str, str] = {}
    start = 0
    for n, end in zip(names, bounds):
        for g in order[start:end]:
            part_of[g] = n
        start = end
    out: dict[str, Dataset] = {}
    by_img = ds.annotations_by_image()
    for n in names:
        ims = [im for im in ds.images if part_of[image_group(dict(im.extra), im.file_name)] == n]
        anns = [a for im in ims for a in by_img.get(im.id, [])]
        out[n] = Dataset(images=ims, annotations=anns, categories=list(ds.categories), info=dict(ds.info),
                         root=ds.root)
    return out


def merge_datasets(parts: list[Dataset]) -> Dataset:
    """One Dataset with fresh image/annotation ids; file names made absolute (the parts' roots differ)."""
    from dataclasses import replace

    from harvestcli.core.io.formats._common import image_source_path

    images, anns = [], []
    for ds in parts:
        root = ds.root or Path(".")
        new_id = {}
        for im in ds.images:
            new_id[im.id] = len(images) + 1
            extra = im.extra
            if isinstance(extra.get("semantic_file"), str) and extra["semantic_file"]:  # DaSNet's semantic maps
                extra = {**extra, "semantic_file": str((root / extra["semantic_file"]).resolve())}
            images.append(replace(im, id=new_id[im.id], file_name=str(image_source_path(ds, im).resolve()),
                                  extra=extra))
        for a in ds.annotations:
            if a.image_id in new_id:
                anns.append(replace(a, id=len(anns) + 1, image_id=new_id[a.image_id]))
    cats = parts[0].categories if parts else []
    return Dataset(images=images, annotations=anns, categories=list(cats), root=Path("/"))


def resolve_image_path(root: Path | None, file_name: str) -> Path:
    """Where an image of a dataset lies: `root/file_name`, or `root/images/file_name` (the common COCO layout
    of a JSON beside an images/ folder) when only that exists."""
    base = Path(root) if root is not None else Path(".")
    p = base / file_name
    if not p.is_file() and (base / "images" / file_name).is_file():
        return base / "images" / file_name
    return p


def samples_from_dataset(ds: Dataset, *, category_ids: Sequence[int], label: str = "dataset") -> list[Sample]:
    """Samples of `ds`; annotations of other categories and crowd regions are left out."""
    cls_of = {int(c): i for i, c in enumerate(category_ids)}
    root = ds.root or Path(".")
    by_img = ds.annotations_by_image()
    out = []
    for im in ds.images:
        boxes, classes = [], []
        for a in by_img.get(im.id, []):
            if a.iscrowd or a.category_id not in cls_of:
                continue
            x, y, w, h = a.bbox_xywh
            if w <= 0 or h <= 0:
                continue
            boxes.append((x, y, x + w, y + h))
            classes.append(cls_of[a.category_id])
        out.append(Sample(path=resolve_image_path(root, im.file_name), boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
                          classes=np.asarray(classes, np.int64), image_id=im.id, width=im.width, height=im.height))
    return out


def read_rgb(path: Path) -> np.ndarray:
    from harvestcli.core.io.images import read_color

    try:
        return read_color(path)
    except InputError:
        raise
    except Exception as err:  # noqa: BLE001 - OpenCV failures become input errors naming the file
        raise InputError(path, f"cannot read image ({err})") from err


def letterbox_params(h: int, w: int, *, size_hw: tuple[int, int]) -> tuple[float, float, float]:
    """Scale and (pad_x, pad_y) that fit an h x w image centred into size_hw keeping its aspect ratio."""
    th, tw = size_hw
    k = min(th / h, tw / w)
    return k, (tw - w * k) / 2, (th - h * k) / 2


def letterbox(image: np.ndarray, *, size_hw: tuple[int, int]) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Resize keeping the aspect ratio and pad (grey 114) to size_hw; returns (image, scale, (pad_x, pad_y)).
    A box maps as `x_out = x * scale + pad_x`."""
    import cv2

    h, w = image.shape[:2]
    k, px, py = letterbox_params(h, w, size_hw=size_hw)
    interp = cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR
    nw, nh = max(1, int(round(w * k))), max(1, int(round(h * k)))  # a 20000x20 image keeps one row
    if (nw, nh) == (w, h):
        resized = image
    else:
        resized = cv2.resize(image, (nw, nh), interpolation=interp)
    out = np.full((size_hw[0], size_hw[1], 3), PAD_VALUE, np.uint8)
    x0, y0 = int(round(px)), int(round(py))
    out[y0:y0 + nh, x0:x0 + nw] = resized[: size_hw[0] - y0, : size_hw[1] - x0]
    return out, k, (float(x0), float(y0))


def inference_shape(h: int, w: int, *, imgsz: int, stride: int = 32) -> tuple[int, int]:
    """The network input (H, W) for an h x w image: longer side `imgsz`, shorter side padded up to a multiple
    of `stride` (rectangular letterbox, e.g. 640x480 -> 480x640 at imgsz 640)."""
    k = imgsz / max(h, w)
    return (int(math.ceil(h * k / stride) * stride), int(math.ceil(w * k / stride) * stride))


def _crop_window(h: int, w: int, *, rng: np.random.Generator, aug: AugmentConfig, imgsz: int) -> tuple[float, float, float] | None:
    """(x0, y0, side) of the square window (image pixels) that the scale-amplifying crop picked, or None."""
    if rng.random() >= aug.crop_p:
        return None
    side_img = min(h, w)
    s = rng.uniform(min(aug.crop_min, side_img), min(aug.crop_max, side_img))
    x0 = rng.uniform(0, w - s)
    y0 = rng.uniform(0, h - s)
    if rng.random() < aug.crop_repeat_p:
        # again, on the crop resized to the training size: a 160-480 px patch of that image
        lo, hi = min(aug.crop_min, imgsz), min(aug.crop_max, imgsz)
        # at most s: where imgsz is the crop minimum, lo == hi == imgsz and the product may round past s
        s2 = min(s, rng.uniform(lo, hi) * s / imgsz)
        x0 += rng.uniform(0, s - s2)
        y0 += rng.uniform(0, s - s2)
        s = s2
    return x0, y0, s


def augment(image: np.ndarray, boxes: np.ndarray, classes: np.ndarray, *, rng: np.random.Generator, imgsz: int,
            aug: AugmentConfig, window: tuple[float, float, float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A training image (imgsz, imgsz, 3) uint8 with its boxes xyxy and classes, by one affine warp
    (crop/letterbox + rotation + flip) and colour jitter. `window` (x0, y0, side): this square instead of the
    random crop (the mosaic's)."""
    import cv2

    h, w = image.shape[:2]
    win = window if window is not None else _crop_window(h, w, rng=rng, aug=aug, imgsz=imgsz)
    if win is None:
        k, px, py = letterbox_params(h, w, size_hw=(imgsz, imgsz))
        tx, ty = px, py
    else:
        x0, y0, s = win
        k = imgsz / s
        tx, ty = -x0 * k, -y0 * k
    a = np.array([[k, 0.0, tx], [0.0, k, ty], [0.0, 0.0, 1.0]])
    angle = rng.uniform(-aug.rotate_deg, aug.rotate_deg) if rng.random() < aug.rotate_p else 0.0
    flip = rng.random() < aug.flip_p
    if angle:
        r = cv2.getRotationMatrix2D((imgsz / 2, imgsz / 2), angle, 1.0)
        a = np.vstack([r, [0, 0, 1]]) @ a
    if flip:
        a = np.array([[-1.0, 0, imgsz], [0, 1, 0], [0, 0, 1]]) @ a
    # pixel centres: x_out + 0.5 = A (x_in + 0.5)
    m = a[:2].copy()
    m[:, 2] += m[:, :2] @ np.array([0.5, 0.5]) - 0.5
    interp = cv2.INTER_AREA if k < 0.75 and not angle else cv2.INTER_LINEAR
    if interp == cv2.INTER_AREA:
        small = cv2.resize(image, (max(1, int(round(w * k))), max(1, int(round(h * k)))), interpolation=cv2.INTER_AREA)
        sx, sy = small.shape[1] / w, small.shape[0] / h
        m2 = a[:2] @ np.diag([1 / sx, 1 / sy, 1.0])
        m2[:, 2] += m2[:, :2] @ np.array([0.5, 0.5]) - 0.5
        out = cv2.warpAffine(small, m2, (imgsz, imgsz), flags=cv2.INTER_LINEAR, borderValue=(PAD_VALUE,) * 3)
    else:
        out = cv2.warpAffine(image, m, (imgsz, imgsz), flags=interp, borderValue=(PAD_VALUE,) * 3)
    # boxes: centre by the affine map; size as the bounding box of the box's inscribed ellipse, rotated
    if len(boxes):
        c = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, np.ones(len(boxes))], 1)
        cn = c @ a[:2].T
        ha, hb = (boxes[:, 2] - boxes[:, 0]) / 2 * k, (boxes[:, 3] - boxes[:, 1]) / 2 * k
        t = math.radians(angle)
        hw = np.sqrt((ha * math.cos(t)) ** 2 + (hb * math.sin(t)) ** 2)
        hh = np.sqrt((ha * math.sin(t)) ** 2 + (hb * math.cos(t)) ** 2)
        nb = np.stack([cn[:, 0] - hw, cn[:, 1] - hh, cn[:, 0] + hw, cn[:, 1] + hh], 1)
        boxes, classes = _clip_boxes(nb, classes, region=(0, 0, imgsz, imgsz), min_visible=aug.min_visible,
                                     min_size=aug.min_size)
    out = jitter_colour(out, rng=rng, aug=aug)
    return out, boxes.reshape(-1, 4).astype(np.float32), classes


def jitter_colour(image: np.ndarray, *, rng: np.random.Generator, aug: AugmentConfig) -> np.ndarray:
    b = rng.uniform(1 - aug.brightness, 1 + aug.brightness)
    c = rng.uniform(1 - aug.contrast, 1 + aug.contrast)
    s = rng.uniform(1 - aug.saturation, 1 + aug.saturation)
    x = image.astype(np.float32) * b
    gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = (x - gray.mean()) * c + gray.mean()
    gray = (gray - gray.mean()) * c + gray.mean()
    x = gray[..., None] + (x - gray[..., None]) * s
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def _clip_boxes(boxes: np.ndarray, classes: np.ndarray, *, region: tuple[float, float, float, float],
                min_visible: float, min_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes clipped to region (x1, y1, x2, y2); those keeping under `min_visible` of their area (or thinner than
    `min_size`) are dropped."""
    if not len(boxes):
        return boxes.reshape(0, 4), classes
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    cb = np.stack([np.clip(boxes[:, 0], region[0], region[2]), np.clip(boxes[:, 1], region[1], region[3]),
                   np.clip(boxes[:, 2], region[0], region[2]), np.clip(boxes[:, 3], region[1], region[3])], 1)
    cw, ch = cb[:, 2] - cb[:, 0], cb[:, 3] - cb[:, 1]
    keep = (cw >= min_size) & (ch >= min_size) & (cw * ch >= min_visible * np.maximum(area, 1e-9))
    return cb[keep].astype(np.float32), classes[keep]


def mosaic(parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], *, rng: np.random.Generator, imgsz: int,
           aug: AugmentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four (image, boxes, classes) as one training image: each at its letterbox scale (longer side imgsz) in one
    quadrant of a 2*imgsz canvas around a random centre, then a square of the canvas (side imgsz / g, g in
    [1 - mosaic_scale, 1 + mosaic_scale], so fruit at g times the letterbox scale) through `augment` (rotation,
    flip, colour). More scenes per step and fruit cut at new places: Ultralytics' mosaic, on LedNet's warp."""
    import cv2

    s = imgsz
    canvas = np.full((2 * s, 2 * s, 3), PAD_VALUE, np.uint8)
    xc, yc = (float(v) for v in rng.uniform(0.5 * s, 1.5 * s, size=2))
    all_boxes, all_classes = [], []
    for i, (image, boxes, classes) in enumerate(parts[:4]):
        h, w = image.shape[:2]
        k = s / max(h, w)
        rw, rh = max(1, int(round(w * k))), max(1, int(round(h * k)))
        img = cv2.resize(image, (rw, rh), interpolation=cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR)
        # corner of the image at the centre: 0 top-left quadrant (its bottom-right corner), 1 top-right, ...
        x0 = xc - rw if i in (0, 2) else xc
        y0 = yc - rh if i in (0, 1) else yc
        ix0, iy0 = int(round(x0)), int(round(y0))
        cx0, cy0 = max(ix0, 0), max(iy0, 0)
        cx1, cy1 = min(ix0 + rw, 2 * s), min(iy0 + rh, 2 * s)
        if cx1 <= cx0 or cy1 <= cy0:
            continue
        canvas[cy0:cy1, cx0:cx1] = img[cy0 - iy0:cy1 - iy0, cx0 - ix0:cx1 - ix0]
        b = boxes.reshape(-1, 4).astype(np.float64) * np.array([rw / w, rh / h, rw / w, rh / h]) + [ix0, iy0, ix0, iy0]
        b, c = _clip_boxes(b, classes, region=(cx0, cy0, cx1, cy1), min_visible=aug.min_visible, min_size=aug.min_size)
        all_boxes.append(b)
        all_classes.append(c)
    boxes = np.concatenate(all_boxes) if all_boxes else np.zeros((0, 4), np.float32)
    classes = np.concatenate(all_classes) if all_classes else np.zeros((0,), np.int64)
    g = rng.uniform(1 - aug.mosaic_scale, 1 + aug.mosaic_scale)
    side = min(2.0 * s, s / g)
    # the square around the canvas centre, shifted by up to 10% of imgsz, inside the canvas
    x0 = float(np.clip(s - side / 2 + rng.uniform(-0.1, 0.1) * s, 0, 2 * s - side))
    y0 = float(np.clip(s - side / 2 + rng.uniform(-0.1, 0.1) * s, 0, 2 * s - side))
    return augment(canvas, boxes, classes, rng=rng, imgsz=imgsz, aug=aug, window=(x0, y0, side))


class SeededDataset(torch.utils.data.Dataset):
    """Training samples whose random choices for sample `index` all come from `rng(index)`, seeded by (seed,
    epoch, index): the same examples whatever the worker count, and on resume. `set_epoch` before each epoch."""

    def __init__(self, samples: Sequence[Any], *, imgsz: int, seed: int, augment_images: bool = True) -> None:
        self.samples = samples
        self.imgsz = imgsz
        self.seed = seed
        self.augment_images = augment_images
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.samples)

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, index])


class TrainDataset(SeededDataset):
    """Augmented training images; `set_epoch` before each epoch (the RNG depends on it)."""

    def __init__(self, samples: list[Sample], *, imgsz: int, seed: int, aug: AugmentConfig | None = None,
                 augment_images: bool = True) -> None:
        super().__init__(samples, imgsz=imgsz, seed=seed, augment_images=augment_images)
        self.aug = aug or AugmentConfig()

    def _mosaic_now(self) -> bool:
        # no draw from the RNG without mosaic: runs without it keep their examples bit for bit
        a = self.aug
        return a.mosaic_p > 0 and (a.mosaic_epochs is None or self.epoch < a.mosaic_epochs)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.samples[index]
        img = read_rgb(s.path)
        if self.augment_images:
            rng = self.rng(index)
            if self._mosaic_now() and rng.random() < self.aug.mosaic_p:
                others = [self.samples[int(i)] for i in rng.integers(0, len(self.samples), size=3)]
                parts = [(img, s.boxes, s.classes)] + [(read_rgb(o.path), o.boxes, o.classes) for o in others]
                order = rng.permutation(4)  # this image in any quadrant
                img, boxes, classes = mosaic([parts[int(i)] for i in order], rng=rng, imgsz=self.imgsz, aug=self.aug)
            else:
                img, boxes, classes = augment(img, s.boxes, s.classes, rng=rng, imgsz=self.imgsz, aug=self.aug)
        else:
            img, k, (px, py) = letterbox(img, size_hw=(self.imgsz, self.imgsz))
            boxes = s.boxes * k + np.array([px, py, px, py], np.float32)
            classes = s.classes
        t = np.concatenate([classes[:, None].astype(np.float32), boxes], 1) if len(boxes) else np.zeros((0, 5), np.float32)
        return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))), torch.from_numpy(t)


def collate(batch: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Images (B, 3, H, W) uint8 and targets (M, 6) [image index, class, x1, y1, x2, y2]."""
    images = torch.stack([b[0] for b in batch])
    ts = [torch.cat([torch.full((len(t), 1), float(i)), t], 1) for i, (_, t) in enumerate(batch)]
    return images, torch.cat(ts) if ts else torch.zeros((0, 6))


class EvalDataset(torch.utils.data.Dataset):
    """Letterboxed images for validation/inference: (image (3, S, S) uint8, index, scale, pad_x, pad_y)."""

    def __init__(self, samples: list[Sample], *, imgsz: int) -> None:
        self.samples = samples
        self.imgsz = imgsz

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int):
        s = self.samples[index]
        img, k, (px, py) = letterbox(read_rgb(s.path), size_hw=(self.imgsz, self.imgsz))
        return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))), index, k, px, py


def eval_collate(batch):
    return (torch.stack([b[0] for b in batch]), [b[1] for b in batch], [b[2] for b in batch],
            [b[3] for b in batch], [b[4] for b in batch])


def epoch_order(n: int, *, seed: int, epoch: int) -> list[int]:
    """The shuffled sample order of an epoch (same on every rank)."""
    g = torch.Generator()
    g.manual_seed(int(seed) * 100003 + int(epoch))
    return torch.randperm(n, generator=g).tolist()


def training_box_sizes(samples: Sequence[Sample], *, imgsz: int, seed: int, aug: AugmentConfig,
                       draws: int = 4) -> np.ndarray:
    """Box sizes (N, 2) as the network sees them in training: each box at the letterbox scale, or at a scale
    drawn from the crop augmentation (`draws` per box); what the anchors are fitted to."""
    rng = np.random.default_rng(seed)
    out = []
    for s in samples:
        if not len(s.boxes):
            continue
        wh = s.boxes[:, 2:] - s.boxes[:, :2]
        side = max(s.width or 1, s.height or 1)
        for _ in range(draws):
            win = _crop_window(s.height or side, s.width or side, rng=rng, aug=aug, imgsz=imgsz)
            k = imgsz / side if win is None else imgsz / win[2]
            out.append(wh * k)
    return np.concatenate(out) if out else np.zeros((0, 2))
