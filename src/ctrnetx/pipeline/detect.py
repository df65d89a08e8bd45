"""Run the keypoint network on frames: keypoints in original-image pixels, confidences, part
probabilities and robot masks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ctrnetx.codecs.heatmap import HeatmapCodec
from ctrnetx.geometry.intrinsics import rescale_pixels
from ctrnetx.models.inference import inference_model
from ctrnetx.models.keypoint_net import KeypointNet


@dataclass
class Detections:
    """`uv (T, K, 2)` px in the original images, `confidence (T, K)`, `part_prob (T, P)`,
    `mask_prob (T, h, w)` at heatmap resolution (stride 4 of the network input)."""

    uv: np.ndarray
    confidence: np.ndarray
    part_prob: np.ndarray
    mask_prob: np.ndarray


def network_input_size(model: KeypointNet, width: int, height: int, scale: float = 1.0) -> tuple[int, int]:
    """Input size for an image of `width` x `height`: the training pixel count (each side times
    `scale`), the image's aspect ratio, both sides multiples of 32."""
    cfg = model.cfg
    area = cfg.input_width * cfg.input_height
    s = scale * np.sqrt(area / (width * height))
    return max(32, int(round(width * s / 32)) * 32), max(32, int(round(height * s / 32)) * 32)


def prepare(images: list[np.ndarray], size: tuple[int, int]) -> torch.Tensor:
    """RGB uint8 images -> `(B, 3, h, w)` float [0, 1] at `size` (w, h), channels-last."""
    arr = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in images])
    x = torch.from_numpy(arr).permute(0, 3, 1, 2).float() / 255.0
    return x.contiguous(memory_format=torch.channels_last)


@torch.no_grad()
def detect(model: KeypointNet, images: list[np.ndarray], decoder: str = "dark", input_scale: float = 1.0) -> Detections:
    """Detect keypoints on RGB images of one size `(H, W, 3)` uint8, at the network input size
    of `network_input_size(..., input_scale)`."""
    h, w = images[0].shape[:2]
    size = network_input_size(model, w, h, input_scale)
    out = inference_model(model)(prepare(images, size))
    codec = HeatmapCodec(model.cfg.stride, model.cfg.sigma_px)
    uv, conf = codec.decode(out.heatmaps, decoder)
    sx, sy = size[0] / w, size[1] / h
    uv = uv.numpy().astype(np.float64)
    uv_orig = rescale_pixels(uv, 1.0 / sx, 1.0 / sy)
    return Detections(uv_orig, conf.numpy(), torch.sigmoid(out.part_logits).numpy(), torch.sigmoid(out.mask_logits[:, 0]).numpy())
