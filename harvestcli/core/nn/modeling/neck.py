"""Necks: a 3-level FPN (1x1 laterals, nearest x2 upsample + add, 3x3 smoothing) and the ASPP block."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from harvestcli.core.nn.modeling.backbone import ConvBNAct


class FPN(nn.Module):
    """Top-down feature pyramid over (C3, C4, C5) -> (P3, P4, P5), each with `out_channels` channels."""

    def __init__(self, in_channels: tuple[int, int, int], out_channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(ConvBNAct(c, out_channels, 1) for c in in_channels)
        self.smooth = nn.ModuleList(ConvBNAct(out_channels, out_channels, 3) for _ in in_channels)
        self.out_channels = (out_channels,) * len(in_channels)

    def forward(self, feats: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        lat = [m(f) for m, f in zip(self.lateral, feats)]
        outs = [lat[-1]]
        for x in reversed(lat[:-1]):
            up = F.interpolate(outs[0], size=x.shape[-2:], mode="nearest")
            outs.insert(0, x + up)
        return tuple(m(o) for m, o in zip(self.smooth, outs))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1x1 conv; 3x3 convs dilated `dilations`; 3x3 max-pool then a 3x3 conv;
    concatenated and fused by a 1x1 conv to `out_channels`."""

    def __init__(self, in_channels: int, out_channels: int, *, branch_channels: int | None = None,
                 dilations: tuple[int, ...] = (1, 3, 6)) -> None:
        super().__init__()
        b = branch_channels or max(in_channels // 2, 8)
        self.branches = nn.ModuleList(
            [ConvBNAct(in_channels, b, 1)] + [ConvBNAct(in_channels, b, 3, d=d) for d in dilations]
        )
        self.pool = nn.Sequential(nn.MaxPool2d(3, 1, 1), ConvBNAct(in_channels, b, 3))
        self.fuse = ConvBNAct(b * (len(dilations) + 2), out_channels, 1)
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ys = [m(x) for m in self.branches] + [self.pool(x)]
        return self.fuse(torch.cat(ys, 1))
