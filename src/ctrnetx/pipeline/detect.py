"""Run the keypoint network on frames: keypoints in original-image pixels, confidences, part
probabilities and robot masks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ctrnetx.codecs.heatmap import HeatmapCodec
from ctrnetx.geometry.intrinsics import rescale_pixels
from ctrnetx.models.inference import inference_model
from ctrnetx.models.keypoint_net import KeypointNet


@dataclass
class Detections:
    """`uv (T, K, 2)` px in the original images, `confidence (T, K)`, `part_prob (T, P)`,
    `mask_prob (T, h, w)` at heatmap resolution (stride 4 of the network input); `zoomed (T,)`
    bool: the frame was detected again on a crop (`detect_zoomed`, `detect_in_window`), None
    when not recorded; `search_window (x0, y0, w, h)` px: where a search found a robot that the
    first pass did not (`search_window`), else None; `windows (T, 4)` int `(x0, y0, w, h)` px:
    the part of each image the network saw (the whole image, or the crop of a second pass), None
    when not recorded."""

    uv: np.ndarray
    confidence: np.ndarray
    part_prob: np.ndarray
    mask_prob: np.ndarray
    zoomed: np.ndarray | None = None
    search_window: tuple[int, int, int, int] | None = None
    windows: np.ndarray | None = None

    def view_diagonal(self, width: int, height: int, min_confidence: float = 0.1) -> float:
        """Median diagonal (px) of the part of the images the network saw, over the frames with a
        keypoint at `min_confidence`; the image's diagonal without `windows`. Detection errors scale with it
        (a pixel of the network's input covers more image pixels in a larger view)."""
        full = float(np.hypot(width, height))
        if self.windows is None:
            return full
        seen = (self.confidence >= min_confidence).any(1)
        diag = np.hypot(self.windows[seen, 2], self.windows[seen, 3])
        return float(np.median(diag)) if len(diag) else full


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
def detect(model: KeypointNet, images: list[np.ndarray], decoder: str = "dark", input_scale: float = 1.0, scales: tuple[float, ...] = (1.0,)) -> Detections:
    """Detect keypoints on RGB images of one size `(H, W, 3)` uint8, at the network input size
    of `network_input_size(..., input_scale)`, or fused over that size times each of `scales`
    (`_run_network`)."""
    h, w = images[0].shape[:2]
    size = network_input_size(model, w, h, input_scale)
    det = _run_network(model, images, size, decoder, scales)
    det.uv = rescale_pixels(det.uv, w / size[0], h / size[1])
    det.windows = np.tile(np.array([0, 0, w, h]), (len(images), 1))
    return det


def scaled_input_size(size: tuple[int, int], scale: float) -> tuple[int, int]:
    """Network input size `(w, h)` `scale` times `size`, both sides multiples of 32."""
    return max(32, int(round(size[0] * scale / 32)) * 32), max(32, int(round(size[1] * scale / 32)) * 32)


def _run_network(model: KeypointNet, images: list[np.ndarray], size: tuple[int, int], decoder: str, scales: tuple[float, ...] = (1.0,)) -> Detections:
    """The network on `images` resized to `size` (w, h); keypoints `uv` in those input pixels.

    With `scales` other than `(1.0,)` the network runs on the images at each of `size` times a
    scale (`scaled_input_size`) and its outputs are fused (multi-scale test-time detection): the
    heatmaps, resampled to the finest of those grids, are averaged before decoding, so a keypoint
    lands where the scales agree and its confidence falls where they do not; the part
    probabilities are averaged, and the mask probabilities on the heatmap grid of `size`."""
    codec = HeatmapCodec(model.cfg.stride, model.cfg.sigma_px)
    if tuple(scales) == (1.0,):
        out = inference_model(model)(prepare(images, size))
        uv, conf = codec.decode(out.heatmaps, decoder)
        return Detections(uv.numpy().astype(np.float64), conf.numpy(), torch.sigmoid(out.part_logits).numpy(), torch.sigmoid(out.mask_logits[:, 0]).numpy())
    sizes = [scaled_input_size(size, s) for s in scales]
    outs = [inference_model(model)(prepare(images, sz)) for sz in sizes]
    finest = max(range(len(sizes)), key=lambda i: sizes[i][0] * sizes[i][1])
    grid = outs[finest].heatmaps.shape[-2:]
    heatmaps = torch.stack([F.interpolate(o.heatmaps.float(), size=grid, mode="bilinear", align_corners=False) for o in outs]).mean(0)
    uv, conf = codec.decode(heatmaps, decoder)
    uv = rescale_pixels(uv.numpy().astype(np.float64), size[0] / sizes[finest][0], size[1] / sizes[finest][1])
    gw, gh = codec.heatmap_size(*size)
    mask = torch.stack([F.interpolate(torch.sigmoid(o.mask_logits.float()), size=(gh, gw), mode="bilinear", align_corners=False)[:, 0] for o in outs]).mean(0)
    part = torch.stack([torch.sigmoid(o.part_logits.float()) for o in outs]).mean(0)
    return Detections(uv, conf.numpy(), part.numpy(), mask.numpy())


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
    # a frame detected on a `RobotTrack`'s crop keeps that result only with at least this share of
    # the keypoints (at `min_confidence`) of the frame the track came from: fewer, and part of the
    # robot may have moved out of the crop
    track_min_share: float = 0.8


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
    return window_around(box, width, height, cfg.target, cfg.max_zoom)


def window_around(box: tuple[float, float, float, float], width: int, height: int, target: float, max_zoom: float) -> tuple[int, int, int, int]:
    """Integer crop `(x0, y0, w, h)` px of the image's aspect ratio, centred on `box` `(u0, v0,
    u1, v1)` px and kept inside the image, in which the box spans `target` of the crop (the larger
    of its width and height shares), at most `max_zoom` times closer than the full image and never
    farther."""
    u0, v0, u1, v1 = box
    span = max((u1 - u0) / width, (v1 - v0) / height)
    zoom = float(np.clip(target / max(span, 1e-6), 1.0, max_zoom))
    cw, ch = int(round(width / zoom)), int(round(height / zoom))
    cx, cy = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    x0 = int(np.clip(round(cx - cw / 2), 0, width - cw))
    y0 = int(np.clip(round(cy - ch / 2), 0, height - ch))
    return x0, y0, cw, ch


@dataclass
class RobotTrack:
    """Where a small robot was in the last frame of one fixed camera's frames, for detecting the
    next frames (in time order) straight on a crop around it: one network pass per frame instead
    of two (`detect_zoomed`).

    `box (u0, v0, u1, v1)` px in the full image: the robot's box in the last frame's crop result
    (from the crop's mask, mapped back), or None when the last frame was not detected on a crop
    (no robot found, or not a small one); `keypoints`: that frame's keypoints at the zoom's
    `min_confidence`. `frames_tried` / `frames_tracked`: how many frames were
    detected on the crop the track gave / were kept from that one pass."""

    box: tuple[float, float, float, float] | None = None
    keypoints: int = 0
    frames_tried: int = 0
    frames_tracked: int = 0


def frame_batches(n: int, batch_size: int, tracked: bool) -> list[range]:
    """The batches, in time order, in which `n` frames of one camera are detected: `batch_size`
    frames each, except that with a `RobotTrack` (`tracked`) the first frame comes alone, so that
    from the second frame on a small robot is detected in one pass (the first batch would
    otherwise need both passes for all its frames)."""
    starts = ([0] + list(range(1, n, batch_size))) if tracked and n > 1 else list(range(0, n, batch_size))
    return [range(a, min(n, b)) for a, b in zip(starts, starts[1:] + [n])]


@torch.no_grad()
def detect_zoomed(model: KeypointNet, images: list[np.ndarray], decoder: str = "dark", input_scale: float = 1.0, zoom: ZoomConfig | None = None, track: RobotTrack | None = None, scales: tuple[float, ...] = (1.0,)) -> Detections:
    """`detect`, then, for frames where the robot is small (`ZoomConfig`), a second pass on a crop
    around it whose keypoints, confidences, part probabilities and mask replace the first's.

    With a `track` holding the robot's box from the frames before these, every frame is first
    detected on the crop that box gives (`zoom_window`), and that single pass is kept for the
    frames whose crop holds the robot (`ZoomConfig.min_keypoints` keypoints and
    `track_min_share` of the track's, its mask's box clear of the crop's edges and still small in
    the image); the others get both passes as without a track. The track is updated from the last frame. Every pass fuses `scales` (`detect`)."""
    if zoom is None:
        first = detect(model, images, decoder, input_scale, scales)
        first.zoomed = np.zeros(len(images), bool)
        return first
    h, w = images[0].shape[:2]
    size = network_input_size(model, w, h, input_scale)
    boxes: list[tuple[float, float, float, float] | None] = [None] * len(images)
    window = zoom_window(track.box, w, h, zoom) if track is not None and track.box is not None else None
    if window is None:
        det = _two_passes(model, images, decoder, input_scale, zoom, size, boxes, scales)
    else:
        crop = _detect_crops(model, images, [window] * len(images), size, decoder, scales)
        need = max(zoom.min_keypoints, int(np.ceil(zoom.track_min_share * track.keypoints)))
        for j in range(len(images)):
            boxes[j] = _robot_in_crop(crop, j, window, w, h, zoom, need)
        rest = [i for i, b in enumerate(boxes) if b is None]
        track.frames_tried += len(images)
        track.frames_tracked += len(images) - len(rest)
        det = _empty(len(images), crop, w, h)
        for i, b in enumerate(boxes):
            if b is not None:
                _paste(det, i, crop, i, window, size, w, h)
        if rest:
            rest_boxes: list = [None] * len(rest)
            again = _two_passes(model, [images[i] for i in rest], decoder, input_scale, zoom, size, rest_boxes, scales)
            for j, i in enumerate(rest):
                _take(det, i, again, j)
                boxes[i] = rest_boxes[j]
    if track is not None:
        track.box = boxes[-1]
        track.keypoints = int((det.confidence[-1] >= zoom.min_confidence).sum())
    return det


def _two_passes(model: KeypointNet, images: list[np.ndarray], decoder: str, input_scale: float, zoom: ZoomConfig, size: tuple[int, int], boxes: list, scales: tuple[float, ...] = (1.0,)) -> Detections:
    """The first pass on the full images, and the second on a crop for the frames with a small
    robot; `boxes[i]` (in place) is set to the robot's box in frame `i`'s crop result, mapped to
    the full image, for the frames the second pass was kept for."""
    h, w = images[0].shape[:2]
    first = detect(model, images, decoder, input_scale, scales)
    first.zoomed = np.zeros(len(images), bool)
    missing = robot_missing(first, zoom)
    todo = []
    for i, m in enumerate(first.mask_prob):
        if missing[i]:
            continue
        box = robot_box(m, w, h, zoom.min_mask_pixels)
        win = zoom_window(box, w, h, zoom) if box is not None else None
        if win is not None:
            todo.append((i, win))
    if not todo:
        return first
    second = _detect_crops(model, [images[i] for i, _ in todo], [win for _, win in todo], size, decoder, scales)
    det = _copy(first)
    for j, (i, win) in enumerate(todo):
        if (second.confidence[j] >= zoom.min_confidence).sum() >= zoom.min_keypoints:
            _paste(det, i, second, j, win, size, w, h)
            boxes[i] = _crop_box(second.mask_prob[j], win, zoom.min_mask_pixels)
    return det


def _crop_box(mask_prob: np.ndarray, window: tuple[int, int, int, int], min_pixels: int) -> tuple[float, float, float, float] | None:
    """The robot's box (`robot_box`) in a crop's mask `(h, w)`, in full-image px."""
    x0, y0, cw, ch = window
    b = robot_box(mask_prob, cw, ch, min_pixels)
    return None if b is None else (b[0] + x0, b[1] + y0, b[2] + x0, b[3] + y0)


def _robot_in_crop(crop: Detections, j: int, window: tuple[int, int, int, int], w: int, h: int, zoom: ZoomConfig, min_keypoints: int) -> tuple[float, float, float, float] | None:
    """The robot's box in full-image px (images `w` x `h`) when result `j` of `_detect_crops` on
    `window` holds the robot: `min_keypoints` keypoints at `zoom.min_confidence`, a mask box
    at least `zoom.border` of the crop from its edges (not cut off by the crop), and a box that
    still asks for a second pass (`zoom_window`); else None."""
    if (crop.confidence[j] >= zoom.min_confidence).sum() < min_keypoints:
        return None
    box = _crop_box(crop.mask_prob[j], window, zoom.min_mask_pixels)
    if box is None:
        return None
    x0, y0, cw, ch = window
    bx, by = zoom.border * cw, zoom.border * ch
    if box[0] - x0 <= bx or box[1] - y0 <= by or box[2] - x0 >= cw - bx or box[3] - y0 >= ch - by:
        return None
    return box if zoom_window(box, w, h, zoom) is not None else None


def _empty(n: int, like: Detections, w: int, h: int) -> Detections:
    """Detections of `n` frames of `w` x `h` images, all zero, shaped like `like`'s frames."""
    return Detections(np.zeros((n,) + like.uv.shape[1:]), np.zeros((n,) + like.confidence.shape[1:], like.confidence.dtype), np.zeros((n,) + like.part_prob.shape[1:], like.part_prob.dtype),
                      np.zeros((n,) + like.mask_prob.shape[1:], np.float32), np.zeros(n, bool), None, np.tile(np.array([0, 0, w, h]), (n, 1)))


def _take(det: Detections, i: int, other: Detections, j: int) -> None:
    """Frame `i` of `det` (in place) becomes frame `j` of `other`."""
    det.uv[i], det.confidence[i], det.part_prob[i], det.mask_prob[i] = other.uv[j], other.confidence[j], other.part_prob[j], other.mask_prob[j]
    det.zoomed[i] = other.zoomed[j]
    det.windows[i] = other.windows[j]


def _copy(det: Detections) -> Detections:
    return Detections(det.uv.copy(), det.confidence.copy(), det.part_prob.copy(), det.mask_prob.copy(), None if det.zoomed is None else det.zoomed.copy(),
                      det.search_window, None if det.windows is None else det.windows.copy())


def _detect_crops(model: KeypointNet, images: list[np.ndarray], windows: list[tuple[int, int, int, int]], size: tuple[int, int], decoder: str, scales: tuple[float, ...] = (1.0,)) -> Detections:
    """The network on crop `windows[j]` `(x0, y0, w, h)` of `images[j]`, each resized to `size`
    (w, h), fused over `scales` (`_run_network`); keypoints in input pixels of the resized crop."""
    crops = []
    for im, (x0, y0, cw, ch) in zip(images, windows):
        interp = cv2.INTER_AREA if cw > size[0] else cv2.INTER_LINEAR
        crops.append(cv2.resize(im[y0 : y0 + ch, x0 : x0 + cw], size, interpolation=interp))
    return _run_network(model, crops, size, decoder, scales)


def _paste(det: Detections, i: int, crop: Detections, j: int, window: tuple[int, int, int, int], size: tuple[int, int], w: int, h: int) -> None:
    """Replace frame `i` of `det` (images `w` x `h`) by result `j` of `_detect_crops` on `window`,
    mapped back exactly (integer crop, pixel centres at integers), and mark it zoomed."""
    x0, y0, cw, ch = window
    det.zoomed[i] = True
    if det.windows is not None:
        det.windows[i] = window
    det.uv[i] = rescale_pixels(crop.uv[j], cw / size[0], ch / size[1]) + np.array([x0, y0])
    det.confidence[i] = crop.confidence[j]
    det.part_prob[i] = crop.part_prob[j]
    # the crop's mask into the full frame's heatmap grid (cells whose centres fall in the crop)
    gh, gw = det.mask_prob.shape[1:]
    mask = crop.mask_prob[j]
    full = np.zeros((gh, gw), np.float32)
    gx0, gx1 = int(np.ceil(x0 * gw / w - 0.5)), int(np.floor((x0 + cw) * gw / w - 0.5)) + 1
    gy0, gy1 = int(np.ceil(y0 * gh / h - 0.5)), int(np.floor((y0 + ch) * gh / h - 0.5)) + 1
    if gx1 > gx0 and gy1 > gy0:
        # grid cell centres in crop-mask coordinates
        mh, mw = mask.shape
        xs = ((np.arange(gx0, gx1) + 0.5) * w / gw - x0) * mw / cw - 0.5
        ys = ((np.arange(gy0, gy1) + 0.5) * h / gh - y0) * mh / ch - 0.5
        mx, my = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
        full[gy0:gy1, gx0:gx1] = cv2.remap(mask, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    det.mask_prob[i] = full


@dataclass
class SearchConfig:
    """A search for a robot that the first pass does not find at all (too small, or too unlike
    the training views at that size), for an episode of one fixed camera.

    Each of up to `sample_frames` frames is cut into overlapping tiles `zoom` times closer than
    the full image (tiles at half-tile steps). A frame finds the robot in its tile with the most
    keypoints at `min_confidence` when that tile has at least `min_keypoints` of them. The robot
    counts as found only when at least `min_share` of the sampled frames find it (clutter gives a
    few confident keypoints in one frame and other ones in the next; a robot seen by a fixed
    camera gives them in every frame). The search window then frames the 5th-95th percentiles of
    all those keypoints (`ZoomConfig.target` / `max_zoom`), and every frame that the first pass
    left without a robot is detected again on that window."""

    zoom: float = 2.5
    sample_frames: int = 8
    min_keypoints: int = 8
    min_share: float = 0.5
    min_confidence: float = 0.1


def search_tiles(width: int, height: int, zoom: float) -> list[tuple[int, int, int, int]]:
    """Overlapping crops `(x0, y0, w, h)` px of a `width` x `height` image, each `zoom` times
    closer than the full image, at about half-tile steps, the last flush with the far edges."""
    cw, ch = int(round(width / zoom)), int(round(height / zoom))
    xs = np.unique(np.linspace(0, width - cw, max(2, int(np.ceil(2 * width / cw)))).round().astype(int))
    ys = np.unique(np.linspace(0, height - ch, max(2, int(np.ceil(2 * height / ch)))).round().astype(int))
    return [(int(x), int(y), cw, ch) for y in ys for x in xs]


@torch.no_grad()
def search_window(model: KeypointNet, images: list[np.ndarray], search: SearchConfig, zoom: ZoomConfig, decoder: str = "dark", input_scale: float = 1.0) -> tuple[int, int, int, int] | None:
    """The window `(x0, y0, w, h)` px in which `images` (RGB `(H, W, 3)` uint8 frames of one
    camera) show the robot, found by `SearchConfig`'s tiles, or None where too few frames find it."""
    h, w = images[0].shape[:2]
    size = network_input_size(model, w, h, input_scale)
    tiles = search_tiles(w, h, search.zoom)
    points, hits = [], 0
    for im in images:
        d = _detect_crops(model, [im] * len(tiles), tiles, size, decoder)
        ok = d.confidence >= search.min_confidence
        j = int(np.argmax(ok.sum(1)))
        if ok[j].sum() < search.min_keypoints:
            continue
        x0, y0, cw, ch = tiles[j]
        points.append(rescale_pixels(d.uv[j][ok[j]], cw / size[0], ch / size[1]) + np.array([x0, y0]))
        hits += 1
    if hits == 0 or hits < search.min_share * len(images):
        return None
    pts = np.concatenate(points)
    (u0, v0), (u1, v1) = np.percentile(pts, 5, axis=0), np.percentile(pts, 95, axis=0)
    return window_around((u0, v0, u1, v1), w, h, zoom.target, zoom.max_zoom)


def robot_missing(det: Detections, zoom: ZoomConfig) -> np.ndarray:
    """`(T,)` bool: frames with fewer than `zoom.min_keypoints` keypoints at `zoom.min_confidence`
    (no robot a pose could rest on)."""
    return (det.confidence >= zoom.min_confidence).sum(1) < zoom.min_keypoints


def detect_in_window(model: KeypointNet, images: list[np.ndarray], det: Detections, frames: list[int], window: tuple[int, int, int, int], min_keypoints: int, min_confidence: float, decoder: str = "dark", input_scale: float = 1.0, scales: tuple[float, ...] = (1.0,)) -> int:
    """Detect `images` (the frames `frames` of `det`) again on `window` and keep, in `det` (in
    place), each result with at least `min_keypoints` keypoints at `min_confidence`. Returns how
    many were kept. The crops are detected fused over `scales` (`_run_network`)."""
    h, w = images[0].shape[:2]
    size = network_input_size(model, w, h, input_scale)
    crop = _detect_crops(model, images, [window] * len(images), size, decoder, scales)
    if det.zoomed is None:
        det.zoomed = np.zeros(len(det.uv), bool)
    kept = 0
    for j, i in enumerate(frames):
        if (crop.confidence[j] >= min_confidence).sum() >= min_keypoints:
            _paste(det, i, crop, j, window, size, w, h)
            kept += 1
    return kept
