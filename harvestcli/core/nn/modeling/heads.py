"""YOLOv3-style detection head: per level a 3x3 conv and a 1x1 prediction conv giving, per anchor,
(tx, ty, tw, th, objectness, class logits...).

Raw output layout per level: (B, A * (5 + C), H, W), anchor-major: channel `a * (5 + C) + k`.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from harvestcli.core.nn.modeling.backbone import ConvBNAct


class YoloHead(nn.Module):
    def __init__(self, in_channels: tuple[int, ...], *, num_classes: int, num_anchors: int = 2,
                 prior_prob: float = 0.01) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.num_anchors = num_anchors
        self.no = 5 + num_classes
        self.convs = nn.ModuleList(ConvBNAct(c, c, 3) for c in in_channels)
        self.preds = nn.ModuleList(nn.Conv2d(c, num_anchors * self.no, 1) for c in in_channels)
        bias0 = -math.log((1 - prior_prob) / prior_prob)  # focal-loss prior: objectness starts near prior_prob
        for p in self.preds:
            nn.init.normal_(p.weight, std=0.01)
            b = p.bias.detach().view(num_anchors, self.no)
            b.zero_()
            b[:, 4] = bias0
            with torch.no_grad():
                p.bias.copy_(b.view(-1))

    def forward(self, feats: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        return [p(c(f)) for c, p, f in zip(self.convs, self.preds, feats)]
