"""Backbones exposing C3/C4/C5 (strides 8/16/32): LW-net, ResNet-18/50/101 (torchvision's state-dict layout),
Darknet-53. Each has `out_channels` (the C3, C4, C5 channel counts) and `strides`; `forward` returns the tuple
(C3, C4, C5)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from harvestcli.core.errors import InputError, ModelError

BACKBONES = ("lwnet", "resnet18", "resnet50", "resnet101", "darknet53")


class ConvBNAct(nn.Sequential):
    """Conv (no bias) + BatchNorm + LeakyReLU(0.1) (or no activation)."""

    def __init__(self, cin: int, cout: int, k: int = 3, s: int = 1, *, d: int = 1, act: bool = True) -> None:
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, s, padding=d * (k // 2), dilation=d, bias=False),
                                   nn.BatchNorm2d(cout)]
        if act:
            layers.append(nn.LeakyReLU(0.1, inplace=True))
        super().__init__(*layers)


# -- LW-net ---------------------------------------------------------------------------------------------------------

class Bottleneck(nn.Module):
    """Residual bottleneck: 1x1 (c -> c/2), 3x3, 1x1 (-> c), added to the input."""

    def __init__(self, c: int) -> None:
        super().__init__()
        m = max(c // 2, 4)
        self.body = nn.Sequential(ConvBNAct(c, m, 1), ConvBNAct(m, m, 3), ConvBNAct(m, c, 1, act=False))
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.body(x))


class DownBlock(nn.Module):
    """Down-sampling block: shortcut = 2x2 max-pool; body = 1x1 conv then a stride-2 3x3 conv.

    With more output than input channels the body makes the extra channels and is concatenated with the
    pooled input; with equal channels the two are added.
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        if cout < cin:
            raise ValueError(f"DownBlock needs cout >= cin, got {cin} -> {cout}")
        self.concat = cout > cin
        body_out = cout - cin if self.concat else cout
        mid = max(cout // 2, 8)
        self.pool = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.body = nn.Sequential(ConvBNAct(cin, mid, 1), ConvBNAct(mid, body_out, 3, 2, act=False))
        self.bn = nn.BatchNorm2d(cout)
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p, b = self.pool(x), self.body(x)
        y = torch.cat([p, b], 1) if self.concat else p + b
        return self.act(self.bn(y))


class LWNet(nn.Module):
    """LW-net: 5 down-sampling blocks and 9 bottleneck residual blocks (1 at stride 4, 2 at 8, 3 at 16, 3 at 32).

    `width` scales every channel count (1.0: stage widths 16/32/96/160/208, C3/C4/C5 = 96/160/208,
    0.89 M parameters = 3.56 MB of fp32 weights, 0.81 GFLOPs at 320x320).
    """

    STAGES = ((16, 0), (32, 1), (96, 2), (160, 3), (208, 3))

    def __init__(self, *, width: float = 1.0) -> None:
        super().__init__()
        self.width = width
        cin = 3
        stages = []
        for c, n in self.STAGES:
            c = max(int(round(c * width / 8)) * 8, 8) if width != 1.0 else c
            c = max(c, cin + 1) if c <= cin else c
            stages.append(nn.Sequential(DownBlock(cin, c), *[Bottleneck(c) for _ in range(n)]))
            cin = c
        self.stages = nn.ModuleList(stages)
        chans = [s[0].bn.num_features for s in stages]
        self.out_channels = (chans[2], chans[3], chans[4])
        self.strides = (8, 16, 32)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        feats = []
        for s in self.stages:
            x = s(x)
            feats.append(x)
        return feats[2], feats[3], feats[4]


# -- ResNet (torchvision layout: conv1, bn1, layer1..4, downsample.0/1) ----------------------------------------------

class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + idt)


class ResBottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # stride on the 3x3 (torchvision v1.5)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + idt)


RESNET_LAYERS = {"resnet18": (BasicBlock, (2, 2, 2, 2)), "resnet50": (ResBottleneck, (3, 4, 6, 3)),
                 "resnet101": (ResBottleneck, (3, 4, 23, 3))}


class ResNet(nn.Module):
    """torchvision's ResNet without `avgpool`/`fc`; parameter names match torchvision's state dict."""

    def __init__(self, depth: str = "resnet18") -> None:
        super().__init__()
        block, layers = RESNET_LAYERS[depth]
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self._cin = 64
        self.layer1 = self._make(block, 64, layers[0], 1)
        self.layer2 = self._make(block, 128, layers[1], 2)
        self.layer3 = self._make(block, 256, layers[2], 2)
        self.layer4 = self._make(block, 512, layers[3], 2)
        e = block.expansion
        self.out_channels = (128 * e, 256 * e, 512 * e)
        self.strides = (8, 16, 32)

    def _make(self, block, planes: int, n: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or self._cin != planes * block.expansion:
            down = nn.Sequential(nn.Conv2d(self._cin, planes * block.expansion, 1, stride, bias=False),
                                 nn.BatchNorm2d(planes * block.expansion))
        layers = [block(self._cin, planes, stride, down)]
        self._cin = planes * block.expansion
        layers += [block(self._cin, planes) for _ in range(1, n)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        return c3, c4, self.layer4(c4)


# -- Darknet-53 -----------------------------------------------------------------------------------------------------

class DarkResidual(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = ConvBNAct(c, c // 2, 1)
        self.conv2 = ConvBNAct(c // 2, c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(self.conv1(x))


class Darknet53(nn.Module):
    """YOLOv3's Darknet-53: stem 32, then (1, 2, 8, 8, 4) residual blocks after each stride-2 conv."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = ConvBNAct(3, 32, 3)
        stages, cin = [], 32
        for c, n in ((64, 1), (128, 2), (256, 8), (512, 8), (1024, 4)):
            stages.append(nn.Sequential(ConvBNAct(cin, c, 3, 2), *[DarkResidual(c) for _ in range(n)]))
            cin = c
        self.stages = nn.ModuleList(stages)
        self.out_channels = (256, 512, 1024)
        self.strides = (8, 16, 32)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        feats = []
        for s in self.stages:
            x = s(x)
            feats.append(x)
        return feats[2], feats[3], feats[4]


def build_backbone(name: str, *, width: float = 1.0) -> nn.Module:
    if name == "lwnet":
        return LWNet(width=width)
    if name in RESNET_LAYERS:
        return ResNet(name)
    if name == "darknet53":
        return Darknet53()
    raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")


def load_pretrained(backbone: nn.Module, path: str | Path) -> list[str]:
    """Load a local checkpoint into `backbone` with strict key matching; returns the keys that were dropped.

    Accepts a bare state dict (torchvision's `resnet18-*.pth`) or a dict holding one under `state_dict`/`model`.
    Classifier keys (`fc.*`, torchvision's head, which this backbone has not) are dropped; every other key
    must match by name and shape. Never downloads.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "no such pretrained weights file")
    try:
        import warnings

        with warnings.catch_warnings():  # torch's pickle-protocol warning: the message below says what matters
            warnings.simplefilter("ignore")
            sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means "not a state dict"
        from harvestcli.core.nn.weights_file import would_run_code

        if would_run_code(p, err):  # torch's own message advises weights_only=False: never
            raise InputError(p, "not a PyTorch state dict (refused: it would run code)") from None
        raise InputError(p, f"not a PyTorch state dict ({type(err).__name__}: {err})") from err
    if isinstance(sd, dict) and not any(isinstance(v, torch.Tensor) for v in sd.values()):
        for key in ("state_dict", "model"):
            if isinstance(sd.get(key), dict):
                sd = sd[key]
                break
    if not isinstance(sd, dict):
        raise InputError(p, "not a state dict (expected a mapping of parameter names to tensors)")
    sd = {k.removeprefix("module."): v for k, v in sd.items()}
    dropped = [k for k in sd if k.startswith("fc.")]
    sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    own = backbone.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    if missing or unexpected:
        raise InputError(p, f"does not match the backbone's keys: {len(missing)} missing (e.g. {missing[:3]}), "
                         f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})")
    bad = [k for k in own if tuple(own[k].shape) != tuple(sd[k].shape)]
    if bad:
        raise InputError(p, f"shape mismatch for {bad[:3]}: file {tuple(sd[bad[0]].shape)} vs "
                         f"model {tuple(own[bad[0]].shape)}")
    try:
        backbone.load_state_dict(sd, strict=True)
    except RuntimeError as err:  # pragma: no cover - covered by the checks above
        raise ModelError(f"{p}: {err}") from err
    return dropped
