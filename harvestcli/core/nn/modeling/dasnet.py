"""DaSNet-v1 and DaSNet-v2 (SPEC §4): one network for apple boxes, apple masks and branch masks.

Both take (B, 3, H, W) float RGB in 0..255 (H, W multiples of 32) and return the raw outputs only, a
`DaSNetOutput`:
- `det`: the YOLO head's raw levels, exactly as LedNet's (B, A * (5 + C), H/s, W/s) for s = 8, 16, 32, so
  `nn.losses.yolo_loss` and `nn.postprocess` apply unchanged;
- `mask_embed`: DaSNet-v2: per level (B, A * D, H/s, W/s) embeddings for the shared mask decoder
  (`model.mask_decoder`); DaSNet-v1: empty (its instance masks come from the semantic map inside each box);
- `semantic`: logits at the input size, (B, 3, H, W) background/apple/branch (v1) or (B, 2, H, W)
  background/branch (v2's branch head);
- `mask_maps`: DaSNet-v2 whose decoder reads the box (`mask_box_channels` > 0): the normalised input (B, 3, H, W)
  and a 1x1 projection of the stride-8 instance features (B, mask_box_channels, H/8, W/8), which the decoder
  samples inside each box (`mask_head.sample_in_boxes`); else empty.
Losses live in `seg_losses`, decoding (boxes, masks pasted into the image, semantic argmax) in `core.segment`.

DaSNet-v1: backbone C3/C4/C5 -> gated FPN (each level's inputs multiplied channel-wise by sigmoid gates, summed,
then batch norm) -> per level ASPP (3x3 convs dilated 1, 3, 6 of `b` channels each + 3x3 max-pool with a 1x1
conv; concatenated; 1x1 to 2b; b = 64 at width 1) -> YOLO head. The semantic head reads the three levels of its
branch, brings them to stride 8 and concatenates them (concat fusion), then 3x3 convs, 1x1 to 3 classes and
bilinear upsampling to the input. Variant A: the semantic head reads the detection branch's ASPP outputs
(GFPN and ASPP shared); B: its own ASPP blocks on the shared GFPN; C: its own GFPN and ASPP (only the backbone
shared).

DaSNet-v2: backbone -> FPN (x2 upsample + add) -> per level ASPP (1x1 + 3x3 dilated 1, 2, 4 + pool branch) ->
instance head (YOLO head: box, objectness, class; plus the mask embedding head). Branch head DeepLab-v3+
style: ASPP on C5, upsampled and concatenated with (projected) C3 and C4 at stride 8, 3x3 convs, 1x1 to
(background, branch), x8 bilinear upsampling.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from harvestcli.core.nn.modeling.backbone import ConvBNAct, build_backbone
from harvestcli.core.nn.modeling.heads import YoloHead
from harvestcli.core.nn.modeling.mask_head import MaskDecoder, MaskEmbedHead
from harvestcli.core.nn.modeling.neck import ASPP, FPN

DASNET_MODELS = ("dasnet-v1", "dasnet-v2")
VARIANTS = ("A", "B", "C")
SCHEDULES = ("M1", "M2")
V1_CLASSES = ("background", "apple", "branch")  # semantic head of v1 = the semantic PNG's values
V2_CLASSES = ("background", "branch")  # branch head of v2


class DaSNetOutput(NamedTuple):
    det: list[torch.Tensor]
    mask_embed: list[torch.Tensor]
    semantic: torch.Tensor | None  # None: DaSNetV2.instances (the branch head not run)
    mask_maps: tuple[torch.Tensor, ...] = ()  # v2 with a box-reading decoder: (normalised input, stride-8 map)


def _scaled(c: int, width: float, *, step: int = 8) -> int:
    return c if width == 1.0 else max(int(round(c * width / step)) * step, step)


# -- DaSNet-v1 parts ----------------------------------------------------------------------------------------------

class GatedFPN(nn.Module):
    """Top-down pyramid whose every level input (the 1x1 lateral of C_i and the upsampled level above) is
    multiplied channel-wise by learnt sigmoid gates; the gated sum goes through batch norm and a 3x3 conv."""

    def __init__(self, in_channels: tuple[int, int, int], out_channels: int) -> None:
        super().__init__()
        n = len(in_channels)
        self.lateral = nn.ModuleList(ConvBNAct(c, out_channels, 1) for c in in_channels)
        # gate logits start at 2 (sigmoid 0.88): nearly an ordinary FPN at initialisation
        self.gate_lateral = nn.Parameter(torch.full((n, out_channels), 2.0))
        self.gate_topdown = nn.Parameter(torch.full((n - 1, out_channels), 2.0))
        self.norm = nn.ModuleList(nn.BatchNorm2d(out_channels) for _ in in_channels)
        self.smooth = nn.ModuleList(ConvBNAct(out_channels, out_channels, 3) for _ in in_channels)
        self.out_channels = (out_channels,) * n

    def forward(self, feats: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        n = len(feats)
        lat = [m(f) * self.gate_lateral[i].sigmoid().view(1, -1, 1, 1) for i, (m, f) in enumerate(zip(self.lateral, feats))]
        outs: list[torch.Tensor] = [None] * n  # type: ignore[list-item]
        outs[-1] = self.smooth[-1](self.norm[-1](lat[-1]))
        for i in range(n - 2, -1, -1):
            up = F.interpolate(outs[i + 1], size=lat[i].shape[-2:], mode="nearest")
            x = lat[i] + up * self.gate_topdown[i].sigmoid().view(1, -1, 1, 1)
            outs[i] = self.smooth[i](self.norm[i](x))
        return tuple(outs)


class ASPPv1(nn.Module):
    """DaSNet-v1's ASPP: 3x3 convs dilated (1, 3, 6) of `branch_channels` each + 3x3 max-pool then a 1x1 conv;
    concatenated; 1x1 conv to `out_channels`."""

    def __init__(self, in_channels: int, *, branch_channels: int = 64, out_channels: int = 128,
                 dilations: tuple[int, ...] = (1, 3, 6)) -> None:
        super().__init__()
        self.branches = nn.ModuleList(ConvBNAct(in_channels, branch_channels, 3, d=d) for d in dilations)
        self.pool = nn.Sequential(nn.MaxPool2d(3, 1, 1), ConvBNAct(in_channels, branch_channels, 1))
        self.fuse = ConvBNAct(branch_channels * (len(dilations) + 1), out_channels, 1)
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fuse(torch.cat([m(x) for m in self.branches] + [self.pool(x)], 1))


class ConcatSemanticHead(nn.Module):
    """Levels (stride 8, 16, 32) -> stride 8, concatenated -> 3x3 convs -> 1x1 to classes -> upsampled to the
    input size (bilinear)."""

    def __init__(self, in_channels: tuple[int, ...], *, channels: int, num_classes: int) -> None:
        super().__init__()
        self.reduce = nn.ModuleList(ConvBNAct(c, channels, 1) for c in in_channels)
        self.fuse = nn.Sequential(ConvBNAct(channels * len(in_channels), channels, 3), ConvBNAct(channels, channels, 3))
        self.cls = nn.Conv2d(channels, num_classes, 1)

    def forward(self, feats: tuple[torch.Tensor, ...], *, out_hw: tuple[int, int]) -> torch.Tensor:
        size = feats[0].shape[-2:]
        xs = [m(f) if i == 0 else F.interpolate(m(f), size=size, mode="bilinear", align_corners=False)
              for i, (m, f) in enumerate(zip(self.reduce, feats))]
        logits = self.cls(self.fuse(torch.cat(xs, 1)))
        return F.interpolate(logits, size=out_hw, mode="bilinear", align_corners=False)


class DaSNetV1(nn.Module):
    def __init__(self, *, backbone: nn.Module, det_fpn: nn.Module, det_aspp: nn.ModuleList, head: nn.Module,
                 seg_fpn: nn.Module | None, seg_aspp: nn.ModuleList | None, semantic_head: nn.Module, variant: str,
                 pixel_mean: list[float], pixel_std: list[float]) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
        self.variant = variant
        # submodules in this order (the parameters' order, which the optimiser's saved state follows)
        self.backbone, self.det_fpn, self.det_aspp, self.head = backbone, det_fpn, det_aspp, head
        self.seg_fpn, self.seg_aspp, self.semantic_head = seg_fpn, seg_aspp, semantic_head
        self.register_buffer("pixel_mean", torch.tensor(pixel_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(pixel_std).view(1, 3, 1, 1), persistent=False)

    def detection_modules(self) -> list[nn.Module]:
        """What detection uses (frozen with the backbone in schedule M2's second phase)."""
        return [self.det_fpn, self.det_aspp, self.head]

    def segmentation_modules(self) -> list[nn.Module]:
        """What only segmentation uses."""
        return [m for m in (self.seg_fpn, self.seg_aspp, self.semantic_head) if m is not None]

    def detect(self, images: torch.Tensor) -> list[torch.Tensor]:
        """The detection levels alone (the `det` of `forward`, computed by the same layers, without the
        segmentation path): what box-only callers need."""
        x = (images - self.pixel_mean) / self.pixel_std
        return self.head(tuple(m(f) for m, f in zip(self.det_aspp, self.det_fpn(self.backbone(x)))))

    def forward(self, images: torch.Tensor) -> DaSNetOutput:
        x = (images - self.pixel_mean) / self.pixel_std
        c = self.backbone(x)
        pd = self.det_fpn(c)
        ad = tuple(m(f) for m, f in zip(self.det_aspp, pd))
        det = self.head(ad)
        if self.variant == "A":
            sf = ad
        elif self.variant == "B":
            sf = tuple(m(f) for m, f in zip(self.seg_aspp, pd))
        else:
            sf = tuple(m(f) for m, f in zip(self.seg_aspp, self.seg_fpn(c)))
        return DaSNetOutput(det=det, mask_embed=[], semantic=self.semantic_head(sf, out_hw=tuple(images.shape[-2:])))


# -- DaSNet-v2 parts ----------------------------------------------------------------------------------------------

class BranchHead(nn.Module):
    """DeepLab-v3+ style: ASPP on C5 -> upsampled to stride 8, concatenated with 1x1 projections of C3 and
    (upsampled) C4 -> two 3x3 convs -> 1x1 to classes -> x8 bilinear upsampling."""

    def __init__(self, in_channels: tuple[int, int, int], *, channels: int, num_classes: int = 2,
                 dilations: tuple[int, ...] = (1, 2, 4)) -> None:
        super().__init__()
        c3, c4, c5 = in_channels
        half = max(channels // 2, 8)
        self.aspp = ASPP(c5, channels, branch_channels=half, dilations=dilations)
        self.proj3 = ConvBNAct(c3, half, 1)
        self.proj4 = ConvBNAct(c4, half, 1)
        self.fuse = nn.Sequential(ConvBNAct(channels + 2 * half, channels, 3), ConvBNAct(channels, channels, 3))
        self.cls = nn.Conv2d(channels, num_classes, 1)

    def forward(self, feats: tuple[torch.Tensor, torch.Tensor, torch.Tensor], *, out_hw: tuple[int, int]) -> torch.Tensor:
        c3, c4, c5 = feats
        size = c3.shape[-2:]
        a = F.interpolate(self.aspp(c5), size=size, mode="bilinear", align_corners=False)
        p4 = F.interpolate(self.proj4(c4), size=size, mode="bilinear", align_corners=False)
        logits = self.cls(self.fuse(torch.cat([a, self.proj3(c3), p4], 1)))
        return F.interpolate(logits, size=out_hw, mode="bilinear", align_corners=False)


class DaSNetV2(nn.Module):
    def __init__(self, *, backbone: nn.Module, neck: nn.Module, aspp: nn.ModuleList, head: nn.Module,
                 mask_embed: nn.Module, mask_decoder: nn.Module, branch_head: nn.Module, pixel_mean: list[float],
                 pixel_std: list[float], mask_proj: nn.Module | None = None) -> None:
        super().__init__()
        # submodules in this order (the parameters' order, which the optimiser's saved state follows)
        self.backbone, self.neck, self.aspp, self.head = backbone, neck, aspp, head
        self.mask_embed, self.mask_decoder = mask_embed, mask_decoder
        self.mask_proj, self.branch_head = mask_proj, branch_head
        self.register_buffer("pixel_mean", torch.tensor(pixel_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(pixel_std).view(1, 3, 1, 1), persistent=False)

    def detection_modules(self) -> list[nn.Module]:
        return [self.neck, self.aspp, self.head]

    def segmentation_modules(self) -> list[nn.Module]:
        return [m for m in (self.mask_embed, self.mask_proj, self.mask_decoder, self.branch_head) if m is not None]

    def detect(self, images: torch.Tensor) -> list[torch.Tensor]:
        """The detection levels alone (the `det` of `forward`, computed by the same layers, without the mask and
        branch paths): what box-only callers need."""
        x = (images - self.pixel_mean) / self.pixel_std
        return self.head(tuple(m(f) for m, f in zip(self.aspp, self.neck(self.backbone(x)))))

    def forward(self, images: torch.Tensor, *, semantic: bool = True) -> DaSNetOutput:
        """`semantic=False`: the branch head is not run (`semantic` None), for callers that need the apples alone."""
        x = (images - self.pixel_mean) / self.pixel_std
        c = self.backbone(x)
        feats = tuple(m(f) for m, f in zip(self.aspp, self.neck(c)))
        maps = (x, self.mask_proj(feats[0])) if self.mask_proj is not None else ()
        sem = self.branch_head(c, out_hw=tuple(images.shape[-2:])) if semantic else None
        return DaSNetOutput(det=self.head(feats), mask_embed=self.mask_embed(feats), semantic=sem, mask_maps=maps)

    def instances(self, images: torch.Tensor) -> DaSNetOutput:
        """Boxes and mask embeddings without the branch head (about a quarter of a forward at 640 on a CPU):
        what `harvest label` needs; `det`, `mask_embed` and `mask_maps` are forward's bit for bit."""
        return self.forward(images, semantic=False)


# -- building -----------------------------------------------------------------------------------------------------

def build_dasnet(config) -> nn.Module:
    """A fresh DaSNet for a `ModelConfig` whose `model` is dasnet-v1 or dasnet-v2 (`variant` picks v1's sharing;
    `mask_size`, `mask_dim`, `mask_box_channels`, `mask_box_scale` shape v2's masks)."""
    backbone = build_backbone(config.backbone, width=config.width)
    w = config.width
    if config.model == "dasnet-v1":
        b = _scaled(config.aspp_branch_channels, w, step=4)
        nc = _scaled(config.neck_channels, w)
        out = 2 * b

        def aspps() -> nn.ModuleList:
            return nn.ModuleList(ASPPv1(nc, branch_channels=b, out_channels=out,
                                        dilations=tuple(config.aspp_dilations)) for _ in range(3))

        variant = config.variant or "B"
        det_fpn = GatedFPN(backbone.out_channels, nc)
        det_aspp = aspps()
        head = YoloHead((out,) * 3, num_classes=config.num_classes, num_anchors=2)
        seg_fpn = GatedFPN(backbone.out_channels, nc) if variant == "C" else None
        seg_aspp = aspps() if variant in ("B", "C") else None
        sem = ConcatSemanticHead((out,) * 3, channels=nc, num_classes=len(V1_CLASSES))
        return DaSNetV1(backbone=backbone, det_fpn=det_fpn, det_aspp=det_aspp, head=head, seg_fpn=seg_fpn,
                        seg_aspp=seg_aspp, semantic_head=sem, variant=variant, pixel_mean=config.pixel_mean,
                        pixel_std=config.pixel_std)
    if config.model == "dasnet-v2":
        nc = _scaled(config.neck_channels, w)
        bc = _scaled(config.aspp_branch_channels, w, step=4)
        neck = FPN(backbone.out_channels, nc)
        aspp = nn.ModuleList(ASPP(nc, nc, branch_channels=bc, dilations=tuple(config.aspp_dilations)) for _ in range(3))
        head = YoloHead((nc,) * 3, num_classes=config.num_classes, num_anchors=2)
        embed = MaskEmbedHead((nc,) * 3, dim=config.mask_dim, num_anchors=2)
        bx = config.mask_box_channels
        decoder = MaskDecoder(config.mask_dim, size=config.mask_size, channels=max(_scaled(32, w), 8), box_channels=bx,
                              box_scale=config.mask_box_scale)
        proj = ConvBNAct(nc, bx, 1) if bx else None
        branch = BranchHead(backbone.out_channels, channels=nc, num_classes=len(V2_CLASSES),
                            dilations=tuple(config.aspp_dilations))
        return DaSNetV2(backbone=backbone, neck=neck, aspp=aspp, head=head, mask_embed=embed, mask_decoder=decoder,
                        branch_head=branch, pixel_mean=config.pixel_mean, pixel_std=config.pixel_std, mask_proj=proj)
    raise ValueError(f"not a DaSNet model: {config.model!r}")


def set_trainable(modules: list[nn.Module], trainable: bool) -> None:
    """requires_grad on every parameter; frozen modules also keep their batch-norm statistics (eval mode)."""
    for m in modules:
        for p in m.parameters():
            p.requires_grad_(trainable)
        if not trainable:
            m.eval()


def frozen_modules(model: nn.Module, *, epoch: int, schedule: str, freeze_epochs: int) -> tuple[list[nn.Module], bool, bool]:
    """(modules frozen in 0-based `epoch`, detection loss on, segmentation loss on).

    DaSNet-v2: the backbone is frozen for the first `freeze_epochs` epochs; all losses always on.
    DaSNet-v1, M1: nothing frozen, all losses on. M2: epochs < freeze_epochs train detection only (segmentation
    modules frozen, no segmentation loss); later epochs train segmentation only with the backbone and the
    detection modules (the shared GFPN/ASPP of variants A and B included) frozen.
    """
    if isinstance(model, DaSNetV2):
        return ([model.backbone] if epoch < freeze_epochs else []), True, True
    if schedule == "M1":
        return [], True, True
    if epoch < freeze_epochs:
        return model.segmentation_modules(), True, False
    return [model.backbone, *model.detection_modules()], False, True
