"""Inference-time folding of batch norm into the convolution before it (the same function of the input, up to
float rounding; ~15% of DaSNet-v2(LW-net)'s CPU forward is batch norm otherwise).

    n = fold_batch_norms(model.eval())   # in place; the model is for inference only afterwards
"""

from __future__ import annotations

import torch
from torch import nn


def fold_batch_norms(model: nn.Module) -> int:
    """Fold every BatchNorm2d that directly follows a Conv2d in an nn.Sequential into that conv (its weight scaled,
    a bias added) and replace the batch norm by nn.Identity; in place, the model must be in eval mode. Returns
    how many were folded. Batch norms not right after a conv (e.g. after a concatenation) stay."""
    if model.training:
        raise ValueError("fold_batch_norms: the model must be in eval mode")
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    n = 0
    for seq in model.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        names = list(seq._modules)
        for a, b in zip(names, names[1:]):
            conv, bn = seq._modules[a], seq._modules[b]
            if (type(conv) is nn.Conv2d and type(bn) is nn.BatchNorm2d and bn.track_running_stats
                    and bn.running_mean is not None and conv.out_channels == bn.num_features):
                with torch.no_grad():
                    seq._modules[a] = fuse_conv_bn_eval(conv, bn)
                seq._modules[b] = nn.Identity()
                n += 1
    return n
