"""Preparing a loaded network for inference only: batch norm folded into the convolution before it.

In eval mode a BatchNorm is a per-channel affine map, so ``bn(conv(x))`` is one convolution with
scaled weights and a bias. Folding it saves a full pass over every feature map and cost volume
(about a tenth of a CPU forward pass at 1152 x 832). The result differs from the unfolded
network by float rounding only (the fixture tests hold); the folded model is not for training
and its state dict no longer has the checkpoint layout.
"""

from __future__ import annotations

import torch
from torch import nn

_BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


@torch.no_grad()
def fold_batch_norm(conv: nn.Conv2d | nn.Conv3d | nn.ConvTranspose3d, bn: nn.Module) -> None:
    """Make ``conv`` compute ``bn(conv(x))`` of eval mode; ``bn`` is left as it was.

    The output channels are the weight's axis 0 for a convolution and axis 1 for a transposed one.
    """
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    axis = 1 if isinstance(conv, nn.modules.conv._ConvTransposeNd) else 0
    shape = [1] * conv.weight.dim()
    shape[axis] = -1
    conv.weight.mul_(scale.reshape(shape))
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    conv.bias = nn.Parameter(bias, requires_grad=False)


def prepare_for_inference(model: nn.Module) -> nn.Module:
    """``model`` in eval mode with every ``.conv`` / ``.bn`` block's batch norm folded in; returns it.

    A block is any submodule with a convolution ``conv`` and a batch norm ``bn`` applied to its
    output (the ConvBnReLU blocks of the feature pyramid and the regularisers); ``bn`` becomes
    an identity.
    """
    model.eval()
    for module in model.modules():
        conv, bn = getattr(module, "conv", None), getattr(module, "bn", None)
        if isinstance(conv, nn.modules.conv._ConvNd) and isinstance(bn, _BATCH_NORMS):
            fold_batch_norm(conv, bn)
            module.bn = nn.Identity()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model
