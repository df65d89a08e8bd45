"""Keypoint network: image -> K keypoint heatmaps (stride 4), a robot mask and per-part visibility.

Backbone EfficientNet-Lite0 (ImageNet init or random), a small FPN decoder to stride 4, then three
heads. Any input size works (multiples of 32 avoid padding); outputs scale with the image.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from ctrnetx.models.backbone import EfficientNetLite0, load_imagenet_weights


@dataclass
class KeypointNetConfig:
    """Everything needed to rebuild the network and interpret its outputs."""

    robot: str = "panda"
    keypoint_set: str = "ctrnetx"
    keypoint_names: list[str] = field(default_factory=list)
    part_names: list[str] = field(default_factory=list)
    input_width: int = 320  # the size the network was trained at; inference resizes to it
    input_height: int = 240
    decoder_channels: int = 64
    stride: int = 4
    sigma_px: float = 4.0

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoint_names)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_dict(cls, d: dict) -> "KeypointNetConfig":
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


def _conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


@dataclass
class KeypointNetOutput:
    """`heatmaps (B, K, H/4, W/4)`, `mask_logits (B, 1, H/4, W/4)`, `part_logits (B, P)`."""

    heatmaps: torch.Tensor
    mask_logits: torch.Tensor
    part_logits: torch.Tensor


class KeypointNet(nn.Module):
    def __init__(self, cfg: KeypointNetConfig, pretrained: bool = True):
        super().__init__()
        if cfg.stride != 4:
            raise ValueError("KeypointNet predicts at stride 4")
        self.cfg = cfg
        self.backbone = EfficientNetLite0()
        if pretrained:
            load_imagenet_weights(self.backbone, include_classifier=False)
        # the classifier head of the backbone is unused here
        self.backbone._conv_head = nn.Identity()
        self.backbone._bn1 = nn.Identity()
        self.backbone._fc = nn.Identity()
        c = cfg.decoder_channels
        self.lateral = nn.ModuleList([nn.Conv2d(ch, c, 1) for ch in EfficientNetLite0.feature_channels])
        self.smooth = nn.Sequential(_conv_bn_relu(c, c), _conv_bn_relu(c, c))
        self.heatmap_head = nn.Conv2d(c, cfg.num_keypoints, 1)
        self.mask_head = nn.Conv2d(c, 1, 1)
        self.part_head = nn.Sequential(nn.Linear(EfficientNetLite0.feature_channels[-1] + c, 128), nn.ReLU(inplace=True), nn.Linear(128, max(1, len(cfg.part_names))))
        nn.init.constant_(self.heatmap_head.bias, 0.0)
        nn.init.normal_(self.heatmap_head.weight, std=0.001)

    def forward(self, images: torch.Tensor) -> KeypointNetOutput:
        """images `(B, 3, H, W)` float in [0, 1] (RGB)."""
        f4, f8, f16, f32 = self.backbone.forward_features(images)
        x = self.lateral[3](f32)
        for lat, f in ((self.lateral[2], f16), (self.lateral[1], f8), (self.lateral[0], f4)):
            x = lat(f) + F.interpolate(x, size=f.shape[-2:], mode="bilinear", align_corners=False)
        x = self.smooth(x)
        pooled = torch.cat([f32.mean((-2, -1)), x.amax((-2, -1))], 1)
        return KeypointNetOutput(self.heatmap_head(x), self.mask_head(x), self.part_head(pooled))
