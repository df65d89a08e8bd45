"""Inference copies of the keypoint network with every BatchNorm folded into its convolution.

Folding changes nothing in eval mode (BatchNorm is then an affine map per channel) and removes a
fifth of the CPU time. `inference_model(model)` keeps one folded copy per model and refolds it
when the model's weights change (for example during self-training).
"""

from __future__ import annotations

import copy
import weakref

import torch
import torch.nn as nn

from ctrnetx.models.backbone import MBConv
from ctrnetx.models.keypoint_net import KeypointNet


@torch.no_grad()
def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> None:
    """Fold `bn` (eval statistics) into `conv` in place."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    conv.weight.mul_(scale.view(-1, 1, 1, 1))
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    conv.bias = nn.Parameter(bias.clone())


def fuse_for_inference(model: KeypointNet) -> KeypointNet:
    """An eval-mode copy of `model` with its BatchNorm layers folded into the convolutions."""
    fused = copy.deepcopy(model).eval()
    bb = fused.backbone
    _fold(bb._conv_stem, bb._bn0)
    bb._bn0 = nn.Identity()
    for block in bb._blocks:
        assert isinstance(block, MBConv)
        pairs = [("_depthwise_conv", "_bn1"), ("_project_conv", "_bn2")]
        if block.expand:
            pairs.insert(0, ("_expand_conv", "_bn0"))
        for conv_name, bn_name in pairs:
            _fold(getattr(block, conv_name), getattr(block, bn_name))
            setattr(block, bn_name, nn.Identity())
    for seq in fused.smooth:
        _fold(seq[0], seq[1])
        seq[1] = nn.Identity()
    for p in fused.parameters():
        p.requires_grad_(False)
    return fused.to(memory_format=torch.channels_last)


_cache: "weakref.WeakKeyDictionary[KeypointNet, tuple[tuple, KeypointNet]]" = weakref.WeakKeyDictionary()


def _signature(model: KeypointNet) -> tuple:
    """Changes when any weight or statistic is replaced or updated in place."""
    return tuple((id(t), t._version) for t in model.state_dict(keep_vars=True).values())


def inference_model(model: KeypointNet) -> KeypointNet:
    """The folded copy of `model`, rebuilt whenever its weights or statistics changed."""
    sig = _signature(model)
    hit = _cache.get(model)
    if hit is None or hit[0] != sig:
        hit = (sig, fuse_for_inference(model))
        _cache[model] = hit
    return hit[1]
