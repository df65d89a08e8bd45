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
    `mask_prob (T, h, w)` at heatmap resolution (stride 4 of the network input); `zoomed (T,)`
    bool: the frame was detected again on a crop (`detect_zoomed`), None when not recorded."""

    uv: np.ndarray
    confidence: np.ndarray
    part_prob: np.ndarray
    mask_prob: np.ndarray
    zoomed: np.ndarray | None = None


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
    det = _run_network(model, images, size, decoder)
    det.uv = rescale_pixels(det.uv, w / size[0], h / size[1])
    return det


def _run_network(model: KeypointNet, images: list[np.ndarray], size: tuple[int, int], decoder: str) -> Detections:
    """The network on `images` resized to `size` (w, h); keypoints `uv` in those input pixels."""
    out = inference_model(model)(prepare(images, size))
    uv, conf = HeatmapCodec(model.cfg.stride, model.cfg.sigma_px).decode(out.heatmaps, decoder)
    return Detections(uv.numpy().astype(np.float64), conf.numpy(), torch.sigmoid(out.part_logits).numpy(), torch.sigmoid(out.mask_logits[:, 0]).numpy())


@dataclass
class ZoomConfig:
    """Second detection pass on a crop around a robot that is small in the image.

    The robot's box comes from the first pass's mask (`mask_prob > 0.5`, the 1st-99th
    percentiles of its pixels). A frame whose box spans less than `below` of the image (the larger
    of its width and height shares) is detected again on a crop of the image's aspect ratio, sized
    so that the box spans `target` of it (at most `max_zoom` times closer), kept inside the
    image. The network sees the robot at about the size it was trained on; the results are mapped
    back to the full image exactly (integer crop, pixel centres at integers). A box within `border`
    of the image's edge is a robot cut off by the frame, not a small one: no second pass. Nor
    when the first pass found fewer than `min_keypoints` keypoints at `min_confidence` (no robot
    a pose could rest on: a crop of clutter gives confident nonsense); and the crop's result is
    kept only where it finds `min_keypoints` too (else the crop missed the robot)."""

    below: float = 0.4
    target: float = 0.6
    max_zoom: float = 3.0
    min_mask_pixels: int = 4  # fewer mask pixels at heatmap resolution: no box, no second pass
    border: float = 0.02  # share of the image's width / height
    min_keypoints: int = 4
    min_confidence: float = 0.1  # the pipeline's default `CalibrationConfig.confidence_threshold`


def robot_box(mask_prob: np.ndarray, width: int, height: int, min_pixels: int = 4) -> tuple[float, float, float, float] | None:
    """Box `(u0, v0, u1, v1)` px in a `width` x `height` image of the robot in a mask `(h, w)`
    at heatmap resolution: the 1st-99th percentiles of the pixels over 0.5; None with fewer
    than `min_pixels` of them."""
    ys, xs = np.nonzero(mask_prob > 0.5)
    if len(xs) < min_pixels:
        return None
    h, w = mask_prob.shape
    sx, sy = width / w, height / h
    x0, x1 = np.percentile(xs, [1, 99])
    y0, y1 = np.percentile(ys, [1, 99])
    return float(x0 * sx), float(y0 * sy), float((x1 + 1) * sx), float((y1 + 1) * sy)


def zoom_window(box: tuple[float, float, float, float], width: int, height: int, cfg: ZoomConfig) -> tuple[int, int, int, int] | None:
    """Integer crop `(x0, y0, w, h)` px of a `width` x `height` image that shows `box` at
    `cfg.target` of its size, or None when the box already spans `cfg.below` or more or reaches
    within `cfg.border` of the image's edge."""
    u0, v0, u1, v1 = box
    span = max((u1 - u0) / width, (v1 - v0) / height)
    bx, by = cfg.border * width, cfg.border * height
    if span >= cfg.below or u0 <= bx or v0 <= by or u1 >= width - bx or v1 >= height - by:
        return None
    zoom = min(cfg.max_zoom, cfg.target / max(span, 1e-6))
    cw, ch = int(round(width / zoom)), int(round(height / zoom))
    cx, cy = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    x0 = int(np.clip(round(cx - cw / 2), 0, width - cw))
    y0 = int(np.clip(round(cy - ch / 2), 0, height - ch))
    return x0, y0, cw, ch


@torch.no_grad()
def detect_zoomed(model: KeypointNet, images: list[np.ndarray], decoder: str = "dark", input_scale: float = 1.0, zoom: ZoomConfig | None = None) -> Detections:
    """`detect`, then, for frames where the robot is small (`ZoomConfig`), a second pass on a crop
    around it whose keypoints, confidences, part probabilities and mask replace the first's."""
    first = detect(model, images, decoder, input_scale)
    first.zoomed = np.zeros(len(images), bool)
    if zoom is None:
        return first
    h, w = images[0].shape[:2]
    size = network_input_size(model, w, h, input_scale)
    found = (first.confidence >= zoom.min_confidence).sum(1)
    todo = []
    for i, m in enumerate(first.mask_prob):
        if found[i] < zoom.min_keypoints:
            continue
        box = robot_box(m, w, h, zoom.min_mask_pixels)
        win = zoom_window(box, w, h, zoom) if box is not None else None
        if win is not None:
            todo.append((i, win))
    if not todo:
        return first
    crops = []
    for i, (x0, y0, cw, ch) in todo:
        crop = images[i][y0 : y0 + ch, x0 : x0 + cw]
        interp = cv2.INTER_AREA if cw > size[0] else cv2.INTER_LINEAR
        crops.append(cv2.resize(crop, size, interpolation=interp))
    second = _run_network(model, crops, size, decoder)
    mask = second.mask_prob
    gh, gw = first.mask_prob.shape[1:]
    det = Detections(first.uv.copy(), first.confidence.copy(), first.part_prob.copy(), first.mask_prob.copy(), first.zoomed.copy())
    for j, (i, (x0, y0, cw, ch)) in enumerate(todo):
        if (second.confidence[j] >= zoom.min_confidence).sum() < zoom.min_keypoints:
            continue
        det.zoomed[i] = True
        det.uv[i] = rescale_pixels(second.uv[j], cw / size[0], ch / size[1]) + np.array([x0, y0])
        det.confidence[i] = second.confidence[j]
        det.part_prob[i] = second.part_prob[j]
        # the crop's mask into the full frame's heatmap grid (cells whose centres fall in the crop)
        gx0, gx1 = int(np.ceil(x0 * gw / w - 0.5)), int(np.floor((x0 + cw) * gw / w - 0.5)) + 1
        gy0, gy1 = int(np.ceil(y0 * gh / h - 0.5)), int(np.floor((y0 + ch) * gh / h - 0.5)) + 1
        if gx1 > gx0 and gy1 > gy0:
            full = np.zeros((gh, gw), np.float32)
            # grid cell centres in crop-mask coordinates
            mh, mw = mask.shape[1:]
            xs = ((np.arange(gx0, gx1) + 0.5) * w / gw - x0) * mw / cw - 0.5
            ys = ((np.arange(gy0, gy1) + 0.5) * h / gh - y0) * mh / ch - 0.5
            mx, my = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
            full[gy0:gy1, gx0:gx1] = cv2.remap(mask[j], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            det.mask_prob[i] = full
    return det
