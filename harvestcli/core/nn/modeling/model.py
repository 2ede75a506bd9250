"""LedNet, composed from built parts (backbone -> FPN -> per-level ASPP -> YOLO head), and its JSON-able config.

`LedNet.forward(images)` takes (B, 3, H, W) float RGB in 0..255 (H, W multiples of 32 are best; any size
works) and returns the raw head outputs only, one (B, A * (5 + C), H/s, W/s) tensor per stride s in (8, 16, 32).
Decoding, scores and NMS live in `postprocess`; losses in `losses`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from harvestcli.core.nn.modeling.backbone import BACKBONES, build_backbone
from harvestcli.core.nn.modeling.heads import YoloHead
from harvestcli.core.nn.modeling.neck import ASPP, FPN

MODELS = ("lednet", "dasnet-v1", "dasnet-v2")  # DaSNets: core/nn/dasnet.py
# Anchors (w, h) in input pixels per level (stride 8, 16, 32); replaced by k-means on the training boxes.
DEFAULT_ANCHORS = (((12.0, 12.0), (20.0, 20.0)), ((30.0, 30.0), (44.0, 44.0)), ((64.0, 64.0), (100.0, 100.0)))


@dataclass(kw_only=True)
class ModelConfig:
    """Everything needed to rebuild a model and turn its raw outputs into boxes (stored in every checkpoint)."""

    model: str = "lednet"
    backbone: str = "lwnet"
    width: float = 1.0  # LW-net channel multiplier
    num_classes: int = 1
    category_ids: list[int] = field(default_factory=lambda: [1])  # class index -> COCO category id
    category_names: list[str] = field(default_factory=lambda: ["apple"])
    anchors: list[list[list[float]]] = field(default_factory=lambda: [[list(a) for a in lvl] for lvl in DEFAULT_ANCHORS])
    strides: list[int] = field(default_factory=lambda: [8, 16, 32])
    neck_channels: int = 64
    aspp_branch_channels: int = 32
    aspp_dilations: list[int] = field(default_factory=lambda: [1, 3, 6])
    imgsz: int = 320  # training size (square, letterboxed)
    pixel_mean: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    pixel_std: list[float] = field(default_factory=lambda: [255.0, 255.0, 255.0])
    variant: str = ""  # dasnet-v1: A, B or C (what detection and segmentation share)
    mask_size: int = 28  # dasnet-v2: side of the box-relative instance masks
    mask_dim: int = 32  # dasnet-v2: per-anchor embedding size fed to the shared mask decoder
    # dasnet-v2: channels of the stride-8 map (plus the RGB input) the mask decoder samples inside each box;
    # 0: the decoder reads the positive pixel's embedding only (checkpoints made before this field)
    mask_box_channels: int = 0
    # dasnet-v2: each mask covers its box scaled by this about the centre, so it can reach past a detected box
    # that cuts the fruit short; 1.0: the box itself (checkpoints made before this field)
    mask_box_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown model {self.model!r}; choose one of {', '.join(MODELS)}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        if len(self.anchors) != 3 or any(len(lvl) != 2 for lvl in self.anchors):
            raise ValueError("anchors must be 3 levels x 2 anchors of (w, h) pixels")
        if len(self.category_ids) != self.num_classes:
            raise ValueError(f"{len(self.category_ids)} category ids for {self.num_classes} classes")
        if not (isinstance(self.mask_box_scale, (int, float)) and math.isfinite(self.mask_box_scale)
                and self.mask_box_scale >= 1.0):
            raise ValueError(f"mask_box_scale must be a finite number >= 1, got {self.mask_box_scale!r}")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in data.items() if k in known})


class LedNet(nn.Module):
    """backbone (C3, C4, C5) -> neck (P3, P4, P5) -> one ASPP per level -> head (raw outputs)."""

    def __init__(self, *, backbone: nn.Module, neck: nn.Module, aspp: nn.ModuleList, head: nn.Module,
                 pixel_mean: list[float], pixel_std: list[float]) -> None:
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        self.aspp = aspp
        self.head = head
        self.register_buffer("pixel_mean", torch.tensor(pixel_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(pixel_std).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = (images - self.pixel_mean) / self.pixel_std
        feats = self.neck(self.backbone(x))
        return self.head(tuple(m(f) for m, f in zip(self.aspp, feats)))


def build_model(config: ModelConfig) -> LedNet:
    """A fresh (randomly initialised) model for `config`."""
    if config.model != "lednet":
        from harvestcli.core.nn.modeling.dasnet import build_dasnet

        return build_dasnet(config)
    backbone = build_backbone(config.backbone, width=config.width)
    nc = config.neck_channels if config.width == 1.0 else max(int(round(config.neck_channels * config.width / 8)) * 8, 8)
    bc = config.aspp_branch_channels if config.width == 1.0 else max(int(round(config.aspp_branch_channels * config.width / 4)) * 4, 4)
    neck = FPN(backbone.out_channels, nc)
    aspp = nn.ModuleList(ASPP(nc, nc, branch_channels=bc, dilations=tuple(config.aspp_dilations)) for _ in range(3))
    head = YoloHead((nc,) * 3, num_classes=config.num_classes, num_anchors=2)
    return LedNet(backbone=backbone, neck=neck, aspp=aspp, head=head, pixel_mean=config.pixel_mean,
                  pixel_std=config.pixel_std)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
