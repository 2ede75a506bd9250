"""Shapes and channel counts of every module; ResNet key layout; pretrained loading."""

from __future__ import annotations

import pytest
import torch

from harvestcli.core.errors import InputError
from harvestcli.core.nn.modeling.backbone import BACKBONES, build_backbone, load_pretrained
from harvestcli.core.nn.modeling.model import ModelConfig, build_model, count_parameters
from harvestcli.core.nn.modeling.neck import ASPP, FPN


def _check_backbone(name: str, h: int, w: int) -> None:
    bb = build_backbone(name).eval()
    with torch.no_grad():
        feats = bb(torch.rand(1, 3, h, w))
    assert len(feats) == 3 and bb.strides == (8, 16, 32)
    for f, c, s in zip(feats, bb.out_channels, bb.strides):
        assert tuple(f.shape) == (1, c, -(-h // s), -(-w // s)), (name, f.shape)


@pytest.mark.parametrize("name", ["lwnet", "resnet18"])
@pytest.mark.parametrize("hw", [(320, 320), (480, 640)])
def test_backbone_shapes(name, hw):
    _check_backbone(name, *hw)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["resnet50", "resnet101", "darknet53"])
def test_big_backbone_shapes(name):
    _check_backbone(name, 480, 640)  # 320x320 follows: the same strides, and 480 = 15 x 32


def test_backbone_channel_counts():
    expect = {"lwnet": (96, 160, 208), "resnet18": (128, 256, 512), "resnet50": (512, 1024, 2048),
              "resnet101": (512, 1024, 2048), "darknet53": (256, 512, 1024)}
    assert set(expect) == set(BACKBONES)
    for name, ch in expect.items():
        assert build_backbone(name).out_channels == ch


def test_lwnet_size_matches_thesis():
    bb = build_backbone("lwnet")
    mb = count_parameters(bb) * 4 / 1e6
    assert 3.0 < mb < 4.0  # thesis: 3.46 MB
    n_down = sum(type(m).__name__ == "DownBlock" for m in bb.modules())
    n_res = sum(type(m).__name__ == "Bottleneck" for m in bb.modules())
    assert (n_down, n_res) == (5, 9)


def test_resnet_state_dict_layout_is_torchvision():
    sd18 = build_backbone("resnet18").state_dict()
    for key in ("conv1.weight", "bn1.running_mean", "bn1.num_batches_tracked", "layer1.0.conv1.weight",
                "layer1.1.bn2.bias", "layer2.0.downsample.0.weight", "layer2.0.downsample.1.running_var",
                "layer4.1.conv2.weight"):
        assert key in sd18
    assert len(sd18) == 120  # torchvision's 122 less fc.weight / fc.bias
    assert tuple(sd18["layer3.0.downsample.0.weight"].shape) == (256, 128, 1, 1)
    sd50 = build_backbone("resnet50").state_dict()
    for key in ("layer1.0.conv3.weight", "layer1.0.downsample.0.weight", "layer3.5.bn3.running_mean",
                "layer4.2.conv2.weight"):
        assert key in sd50
    assert len(sd50) == 318
    assert tuple(sd50["layer2.0.conv2.weight"].shape) == (128, 128, 3, 3)  # stride on the 3x3 (v1.5)


def test_load_pretrained_strict(tmp_path):
    src = build_backbone("resnet18")
    sd = dict(src.state_dict())
    sd["fc.weight"], sd["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    f = tmp_path / "resnet18.pth"
    torch.save(sd, f)
    dst = build_backbone("resnet18")
    assert load_pretrained(dst, f) == ["fc.weight", "fc.bias"]
    assert torch.equal(dst.state_dict()["layer4.1.conv2.weight"], src.state_dict()["layer4.1.conv2.weight"])
    del sd["layer1.0.conv1.weight"]
    torch.save(sd, f)
    with pytest.raises(InputError, match="resnet18.pth.*missing"):
        load_pretrained(build_backbone("resnet18"), f)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="junk.pth"):
        load_pretrained(build_backbone("resnet18"), tmp_path / "junk.pth")


def test_fpn_aspp_and_lednet_outputs():
    fpn = FPN((16, 32, 64), 24)
    feats = (torch.rand(2, 16, 40, 30), torch.rand(2, 32, 20, 15), torch.rand(2, 64, 10, 8))
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [(2, 24, 40, 30), (2, 24, 20, 15), (2, 24, 10, 8)]
    aspp = ASPP(24, 32, branch_channels=8)
    assert tuple(aspp(outs[0]).shape) == (2, 32, 40, 30)
    assert len(aspp.branches) == 4  # 1x1 + dilations 1, 3, 6 (+ the max-pool branch)
    cfg = ModelConfig(width=0.25, num_classes=2, category_ids=[1, 2], category_names=["apple", "branch"])
    m = build_model(cfg).eval()
    with torch.no_grad():
        raw = m(torch.rand(1, 3, 480, 640) * 255)
    assert [tuple(r.shape) for r in raw] == [(1, 14, 60, 80), (1, 14, 30, 40), (1, 14, 15, 20)]


def test_model_config_json_round_trip():
    import json

    cfg = ModelConfig(backbone="resnet18", anchors=[[[1, 2], [3, 4]], [[5, 6], [7, 8]], [[9, 10], [11, 12]]])
    assert ModelConfig.from_dict(json.loads(cfg.to_json())) == cfg
    with pytest.raises(ValueError, match="backbone"):
        ModelConfig(backbone="vgg")
