"""DaSNet-v2's instance masks: a per-anchor embedding at every cell, one shared decoder that reconstructs a
fixed-size mask (e.g. 28x28) from the single positive cell's embedding (SPRNet-style), and the geometry that
maps such a box-relative mask into the image (`paste_masks`) and back (`box_mask_targets`).

The decoder's box input (`box_channels` > 0): besides the embedding, the decoder reads, on the same m x m grid of
the box, the normalised RGB input and a `box_channels`-channel stride-8 map (`sample_in_boxes`), fused with the
embedding's reconstruction before the last convs. Measured on the synthetic test set, the embedding-only
decoder learns no more than the box's shape (mean mask IoU 0.575, a filled ellipse in the same box 0.577); the
visible part of an occluded fruit is a per-pixel question the box's pixels answer. `box_channels=0` is the
embedding-only decoder (and the checkpoints made with it).

Box-relative mask convention: an m x m mask covers the box (x0, y0, x1, y1) exactly; mask pixel (u, v) (centre
at u + 0.5) sits at image x = x0 + (u + 0.5) * (x1 - x0) / m, i.e. image pixel centres x + 0.5. Both directions
use this one affine map, so a mask resampled from the image and pasted back lands on the same pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from harvestcli.core.nn.modeling.backbone import ConvBNAct


class MaskEmbedHead(nn.Module):
    """Per level: 3x3 conv + 1x1 conv giving `num_anchors * dim` channels (anchor-major: channel a * dim + k),
    the embedding each anchor's positive cell hands to the decoder."""

    def __init__(self, in_channels: tuple[int, ...], *, dim: int, num_anchors: int = 2) -> None:
        super().__init__()
        self.dim = dim
        self.num_anchors = num_anchors
        self.convs = nn.ModuleList(ConvBNAct(c, c, 3) for c in in_channels)
        self.preds = nn.ModuleList(nn.Conv2d(c, num_anchors * dim, 1) for c in in_channels)

    def forward(self, feats: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        return [p(c(f)) for c, p, f in zip(self.convs, self.preds, feats)]


def gather_embeddings(embeds: list[torch.Tensor], *, level: int, b: torch.Tensor, a: torch.Tensor, gy: torch.Tensor,
                      gx: torch.Tensor, num_anchors: int) -> torch.Tensor:
    """Embeddings (n, dim) of the cells (b, a, gy, gx) of one level's raw embedding map (B, A*dim, H, W)."""
    e = embeds[level]
    bsz, ch, h, w = e.shape
    e = e.view(bsz, num_anchors, ch // num_anchors, h, w)
    return e[b, a, :, gy, gx]


class MaskDecoder(nn.Module):
    """Shared decoder: embedding (n, dim) [+ box maps (n, 3 + box_channels, size, size)] -> mask logits (n, size,
    size).

    Linear to a (c, size/4, size/4) seed, then two x2 (bilinear) upsampling stages of 3x3 convs; with
    `box_channels`, the box maps (`sample_in_boxes`) go through a 3x3 conv and are concatenated with that, then
    two 3x3 convs; a 1x1 conv gives one logit per pixel. No batch norm: the number of positives varies from batch
    to batch."""

    def __init__(self, dim: int, *, size: int = 28, channels: int = 32, box_channels: int = 0,
                 box_scale: float = 1.0) -> None:
        super().__init__()
        if size % 4:
            raise ValueError(f"mask size must be a multiple of 4, got {size}")
        if box_scale < 1.0:
            raise ValueError(f"mask box scale must be at least 1, got {box_scale}")
        self.size = size
        self.box_scale = float(box_scale)  # the mask covers the box scaled by this about its centre (`mask_boxes`)
        self.seed_hw = size // 4
        self.channels = channels
        self.box_channels = box_channels
        self.fc = nn.Linear(dim, channels * self.seed_hw * self.seed_hw)
        act = nn.LeakyReLU(0.1, inplace=True)
        self.stage1 = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), act)
        self.stage2 = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.LeakyReLU(0.1, inplace=True))
        self.stage3 = nn.Sequential(nn.Conv2d(channels, channels // 2, 3, padding=1), nn.LeakyReLU(0.1, inplace=True))
        if box_channels:
            half = channels // 2
            self.box_in = nn.Sequential(nn.Conv2d(3 + box_channels, half, 3, padding=1), nn.LeakyReLU(0.1, inplace=True))
            self.fuse = nn.Sequential(nn.Conv2d(2 * half, half, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
                                      nn.Conv2d(half, half, 3, padding=1), nn.LeakyReLU(0.1, inplace=True))
        self.out = nn.Conv2d(channels // 2, 1, 1)

    def forward(self, z: torch.Tensor, box_maps: torch.Tensor | None = None) -> torch.Tensor:
        n = z.shape[0]
        x = F.leaky_relu(self.fc(z), 0.1).view(n, self.channels, self.seed_hw, self.seed_hw)
        x = self.stage1(x)
        x = self.stage2(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False))
        x = self.stage3(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False))
        if self.box_channels:
            if box_maps is None:
                raise ValueError("this mask decoder reads the box's maps (box_maps=None given)")
            x = self.fuse(torch.cat([x, self.box_in(box_maps.to(x.dtype))], 1))
        return self.out(x)[:, 0]


def sample_in_boxes(maps: tuple[torch.Tensor, ...], *, image_index: torch.Tensor, boxes: torch.Tensor, size: int,
                    input_hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples (n, sum of channels, size, size) float32 of maps (each (B, C, h, w) covering the whole
    (H, W) = `input_hw` input, any stride) on the box-relative grid of `boxes` (n, 4) xyxy input pixels of images
    `image_index` (n,): mask pixel (u, v) at input x = x0 + (u + 0.5) (x1 - x0) / size (the module's
    convention); zero outside the input."""
    n = len(boxes)
    dev = maps[0].device
    out = torch.zeros((n, sum(m.shape[1] for m in maps), size, size), device=dev, dtype=torch.float32)
    if not n:
        return out
    boxes = boxes.float().to(dev)
    image_index = image_index.to(dev)
    t = (torch.arange(size, device=dev, dtype=torch.float32) + 0.5) / size
    # align_corners=False: -1..1 spans the input's outer edges whatever the map's stride
    gx = (boxes[:, 0:1] + t[None] * (boxes[:, 2:3] - boxes[:, 0:1])) / float(input_hw[1]) * 2 - 1  # (n, size)
    gy = (boxes[:, 1:2] + t[None] * (boxes[:, 3:4] - boxes[:, 1:2])) / float(input_hw[0]) * 2 - 1
    grid = torch.stack([gx[:, None, :].expand(n, size, size), gy[:, :, None].expand(n, size, size)], -1)
    for b in torch.unique(image_index).tolist():
        sel = torch.nonzero(image_index == b).flatten()
        g = grid[sel].reshape(1, len(sel) * size, size, 2)
        parts = [F.grid_sample(m[b:b + 1].float(), g, mode="bilinear", padding_mode="zeros", align_corners=False)
                 for m in maps]  # (1, C, k * size, size)
        out[sel] = torch.cat(parts, 1).view(-1, len(sel), size, size).transpose(0, 1)
    return out


def mask_boxes(boxes: torch.Tensor, *, scale: float) -> torch.Tensor:
    """The boxes (n, 4) xyxy a mask is relative to: `boxes` scaled by `scale` about their centres (1: the boxes
    themselves). A scale above 1 lets the mask reach past a detected box that cuts the fruit short."""
    if scale == 1.0:
        return boxes
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    half = (boxes[:, 2:] - boxes[:, :2]) * (scale / 2)
    return torch.cat([c - half, c + half], 1)


def resample_box_masks(masks: torch.Tensor, *, src_boxes: torch.Tensor, dst_boxes: torch.Tensor) -> torch.Tensor:
    """Box-relative masks (n, m, m) of `src_boxes` (n, 4) -> the same masks relative to `dst_boxes` (n, 4), by
    bilinear sampling in this module's pixel convention; zero outside the source box. Exact up to interpolation
    when each mask lies within its source box (a ground-truth mask and its tight box)."""
    n, m = masks.shape[0], masks.shape[-1]
    if not n:
        return masks
    src, dst = src_boxes.float(), dst_boxes.float()
    t = (torch.arange(m, device=masks.device, dtype=torch.float32) + 0.5) / m
    sw = (src[:, 2:3] - src[:, 0:1]).clamp_min(1e-6)
    sh = (src[:, 3:4] - src[:, 1:2]).clamp_min(1e-6)
    gx = (dst[:, 0:1] + t[None] * (dst[:, 2:3] - dst[:, 0:1]) - src[:, 0:1]) / sw * 2 - 1  # (n, m)
    gy = (dst[:, 1:2] + t[None] * (dst[:, 3:4] - dst[:, 1:2]) - src[:, 1:2]) / sh * 2 - 1
    grid = torch.stack([gx[:, None, :].expand(n, m, m), gy[:, :, None].expand(n, m, m)], -1)
    out = F.grid_sample(masks.float()[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[:, 0]


def decode_masks(decoder: MaskDecoder, z: torch.Tensor, *, mask_maps: tuple[torch.Tensor, ...],
                 image_index: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Mask logits (n, m, m) of the embeddings `z` (n, D) for `boxes` (n, 4) xyxy input pixels of the batch's
    images `image_index` (n,); `mask_maps` is `DaSNetOutput.mask_maps` (the normalised input first)."""
    if not decoder.box_channels:
        return decoder(z)
    if not mask_maps:
        raise ValueError("the mask decoder reads box maps but the model gave none")
    hw = tuple(mask_maps[0].shape[-2:])
    maps = sample_in_boxes(mask_maps, image_index=image_index, boxes=boxes, size=decoder.size, input_hw=hw)
    return decoder(z, maps)


# -- geometry (numpy + OpenCV) ------------------------------------------------------------------------------------

def _mask_to_image_affine(box_xyxy: np.ndarray, m: int, *, ox: int = 0, oy: int = 0) -> np.ndarray:
    """2x3 affine taking mask pixel coordinates to pixel coordinates of an image region starting at (ox, oy)."""
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    sx, sy = (x1 - x0) / m, (y1 - y0) / m
    # x_img + 0.5 = x0 + (u + 0.5) * sx  ->  x_img = sx * u + (x0 + 0.5 * sx - 0.5)
    return np.array([[sx, 0.0, x0 + 0.5 * sx - 0.5 - ox], [0.0, sy, y0 + 0.5 * sy - 0.5 - oy]], np.float64)


def box_region(box_xyxy, *, height: int, width: int) -> tuple[int, int, int, int] | None:
    """The integer pixel region (x0, y0, x1, y1) of the image that a box's mask can touch, or None (empty)."""
    x0 = int(np.clip(np.floor(box_xyxy[0]), 0, width))
    y0 = int(np.clip(np.floor(box_xyxy[1]), 0, height))
    x1 = int(np.clip(np.ceil(box_xyxy[2]), 0, width))
    y1 = int(np.clip(np.ceil(box_xyxy[3]), 0, height))
    if x1 <= x0 or y1 <= y0 or box_xyxy[2] <= box_xyxy[0] or box_xyxy[3] <= box_xyxy[1]:
        return None
    return x0, y0, x1, y1


def _region(box: tuple[float, float, float, float], *, height: int, width: int) -> tuple[int, int, int, int] | None:
    """`box_region` for a box of Python floats, without numpy's per-scalar cost (the same integers)."""
    bx0, by0, bx1, by1 = box
    if not (math.isfinite(bx0) and math.isfinite(by0) and math.isfinite(bx1) and math.isfinite(by1)):
        return box_region(np.asarray(box, np.float64), height=height, width=width)
    x0 = min(max(math.floor(bx0), 0), width)
    y0 = min(max(math.floor(by0), 0), height)
    x1 = min(max(math.ceil(bx1), 0), width)
    y1 = min(max(math.ceil(by1), 0), height)
    if x1 <= x0 or y1 <= y0 or bx1 <= bx0 or by1 <= by0:
        return None
    return x0, y0, x1, y1


def _centres_inside(lo: int, hi: int, b0: float, b1: float) -> tuple[int, int]:
    """The pixels [a, b) of lo..hi-1 whose centres (x + 0.5) lie within [b0, b1] (a contiguous run)."""
    c = np.arange(lo, hi) + 0.5
    idx = np.flatnonzero((c >= b0) & (c <= b1))
    return (lo + int(idx[0]), lo + int(idx[-1]) + 1) if len(idx) else (lo, lo)


def empty_masks(n: int, *, height: int, width: int) -> np.ndarray:
    """(n, height, width) bool zeros, each mask column-major in memory (what COCO RLE encodes without a copy)."""
    return np.zeros((n, width, height), bool).transpose(0, 2, 1)


def paste_masks_into(out: np.ndarray, masks: np.ndarray, boxes_xyxy: np.ndarray, *, rows: Sequence[int] | None = None,
                     threshold: float = 0.5) -> list[tuple[int, int, int, int] | None]:
    """Paste box-relative mask probabilities (n, m, m) into rows `rows` (default 0..n-1) of `out` (N, H, W) bool
    zeros, as `paste_masks` does; returns per mask the region (x0, y0, x1, y1) outside of which it stays False
    (None: nothing pasted). Only the box's region of `out` is touched."""
    import cv2

    masks = np.asarray(masks, np.float32)
    boxes = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    height, width = out.shape[1:]
    m = masks.shape[-1]
    regions: list[tuple[int, int, int, int] | None] = []
    for i, (mk, box) in enumerate(zip(masks, boxes.tolist())):
        r = _region(box, height=height, width=width)
        if r is None:
            regions.append(None)
            continue
        x0, y0, x1, y1 = r
        a = _mask_to_image_affine(box, m, ox=x0, oy=y0)
        region = cv2.warpAffine(mk, a, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # pixels whose centre lies outside the box stay off: a sub-rectangle of the region
        xa, xb = _centres_inside(x0, x1, box[0], box[2])
        ya, yb = _centres_inside(y0, y1, box[1], box[3])
        if xb > xa and yb > ya:
            row = i if rows is None else rows[i]
            np.greater_equal(region[ya - y0:yb - y0, xa - x0:xb - x0], threshold, out=out[row, ya:yb, xa:xb])
            regions.append((xa, ya, xb, yb))
        else:
            regions.append(None)
    return regions


def paste_masks(masks: np.ndarray, boxes_xyxy: np.ndarray, *, height: int, width: int,
                threshold: float = 0.5, out: np.ndarray | None = None) -> np.ndarray:
    """Box-relative mask probabilities (N, m, m) -> full-image boolean masks (N, height, width): each mask is
    resampled (bilinear) into its box and thresholded; nothing lands outside the box or the image. `out`: an
    (N, height, width) bool array of zeros to paste into (default `empty_masks`: column-major masks)."""
    boxes = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    if out is None:
        out = empty_masks(len(boxes), height=height, width=width)
    if len(boxes):
        paste_masks_into(out, masks, boxes, threshold=threshold)
    return out


def box_mask_targets(masks: np.ndarray, boxes_xyxy: np.ndarray, *, size: int) -> np.ndarray:
    """Full-image masks (N, H, W) bool/float -> box-relative soft targets (N, size, size) float32 in [0, 1], by
    the inverse of `paste_masks`' mapping (the box is supersampled 2x per mask pixel, so large boxes average)."""
    import cv2

    masks = np.asarray(masks)
    boxes = np.asarray(boxes_xyxy, np.float64).reshape(-1, 4)
    out = np.zeros((len(boxes), size, size), np.float32)
    for i, (mk, box) in enumerate(zip(masks, boxes)):
        if box[2] <= box[0] or box[3] <= box[1]:
            continue
        fine = 2 * size
        a = _mask_to_image_affine(box, fine)
        sampled = cv2.warpAffine(mk.astype(np.float32), a, (fine, fine), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        out[i] = cv2.resize(sampled, (size, size), interpolation=cv2.INTER_AREA)
    return np.clip(out, 0.0, 1.0)
