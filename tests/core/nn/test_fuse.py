"""nn.fuse: batch norms folded into the convs before them give the same outputs up to float rounding."""

from __future__ import annotations

import copy

import pytest

torch = pytest.importorskip("torch")


def test_folded_dasnet_v2_matches_within_float_tolerance():
    from harvestcli.core.nn.modeling.fuse import fold_batch_norms
    from harvestcli.core.nn.modeling.model import ModelConfig, build_model

    torch.manual_seed(0)
    net = build_model(ModelConfig(model="dasnet-v2", width=0.25, aspp_dilations=[1, 2, 4], mask_box_channels=8))
    for m in net.modules():  # batch norms with statistics and affine parameters of their own
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    net.eval()
    folded = copy.deepcopy(net)
    n = fold_batch_norms(folded)
    from harvestcli.core.nn.modeling.backbone import ConvBNAct

    blocks = [m for m in folded.modules() if isinstance(m, ConvBNAct)]
    assert n == len(blocks) > 20 and not any(isinstance(c, torch.nn.BatchNorm2d) for m in blocks for c in m)
    x = torch.rand(1, 3, 64, 96) * 255
    with torch.no_grad():
        a, b = net(x), folded(x)
    for p, q in zip([*a.det, *a.mask_embed, a.semantic, *a.mask_maps], [*b.det, *b.mask_embed, b.semantic, *b.mask_maps]):
        torch.testing.assert_close(p, q, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="eval"):
        fold_batch_norms(copy.deepcopy(net).train())
