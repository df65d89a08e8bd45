"""2D drawing helpers: keypoints, mask outlines and image grids (numpy / OpenCV, RGB uint8)."""

from __future__ import annotations

import cv2
import numpy as np

PART_COLORS = [(230, 60, 60), (60, 120, 230), (60, 200, 90), (230, 180, 40), (180, 70, 200), (40, 200, 200)]


def part_color(index: int) -> tuple[int, int, int]:
    return PART_COLORS[index % len(PART_COLORS)]


def draw_keypoints(img: np.ndarray, uv: np.ndarray, colors, hollow=None, radius: int = 3) -> np.ndarray:
    """Draw keypoints `uv (K, 2)` (pixels); `hollow (K,)` marks occluded / low-confidence ones."""
    out = img.copy()
    h, w = out.shape[:2]
    for k, (u, v) in enumerate(np.asarray(uv, dtype=np.float64)):
        if not (np.isfinite(u) and np.isfinite(v)) or u < -0.5 or v < -0.5 or u > w - 0.5 or v > h - 0.5:
            continue
        c = tuple(int(x) for x in colors[k])
        center = (int(round(u * 4)), int(round(v * 4)))  # sub-pixel via shift=2
        thick = 1 if hollow is not None and hollow[k] else -1
        cv2.circle(out, center, radius * 4, c, thick, lineType=cv2.LINE_AA, shift=2)
    return out


def draw_mask_outline(img: np.ndarray, mask: np.ndarray, color=(255, 255, 0), thickness: int = 1, fill_alpha: float = 0.0) -> np.ndarray:
    """Outline (and optionally tint) a boolean mask `(H, W)` on an image."""
    out = img.copy()
    m = mask.astype(np.uint8)
    if fill_alpha > 0:
        tint = np.zeros_like(out)
        tint[:] = color
        sel = m > 0
        out[sel] = (out[sel] * (1 - fill_alpha) + tint[sel] * fill_alpha).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, color, thickness, lineType=cv2.LINE_AA)
    return out


def fit_label_lines(text: str, width: int, scale: float) -> list[str]:
    """`text` broken at spaces into lines that each fit `width` px at font `scale` (a word
    longer than the width gets a line of its own)."""
    lines: list[str] = []
    for word in text.split():
        trial = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width:
            lines[-1] = trial
        else:
            lines.append(word)
    return lines


def put_label(img: np.ndarray, text: str, org=(4, 4), scale: float | None = None) -> np.ndarray:
    """Text in the top-left corner on a dark band, wrapped to the image width; the font scales
    with the image (0.35 at 320 px wide) so captions stay readable on small frames."""
    out = img.copy()
    h, w = out.shape[:2]
    scale = scale if scale is not None else max(0.35, 0.35 * w / 320)
    (_, th), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    step = th + base + 3
    lines = fit_label_lines(text, w - 2 * org[0], scale)
    band = out[: org[1] + step * len(lines) + 2]
    band[:] = (band * 0.45).astype(out.dtype)
    for i, line in enumerate(lines):
        y = org[1] + th + 1 + i * step
        cv2.putText(out, line, (org[0], y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def image_grid(images: list[np.ndarray], cols: int = 4, tile_width: int = 320) -> np.ndarray:
    """Tile RGB images into one grid, each resized to `tile_width` keeping its aspect ratio."""
    if not images:
        raise ValueError("image_grid needs at least one image")
    tiles = []
    th = None
    for img in images:
        h, w = img.shape[:2]
        th = th or int(round(h * tile_width / w))
        tiles.append(cv2.resize(img, (tile_width, th), interpolation=cv2.INTER_AREA))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r * cols : (r + 1) * cols], 1) for r in range(len(tiles) // cols)]
    return np.concatenate(rows, 0)
