"""Training-time augmentation for sim-to-real: geometric (scale, shift, small rotation, applied
to image, mask and keypoints alike) and photometric (colour, blur, noise, occluding patches).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ctrnetx.render.randomize import ImageConfig, degrade_image, procedural_image


@dataclass
class AugmentConfig:
    scale: tuple[float, float] = (0.75, 1.3)
    shift: float = 0.15  # fraction of the image size
    rotate_deg: float = 10.0
    p_geometric: float = 0.8
    p_photometric: float = 0.8
    p_grayscale: float = 0.05
    p_cutout: float = 0.3  # random textured patches over the image (unlabelled occluders)
    cutout_size: tuple[float, float] = (0.05, 0.3)


def random_affine(rng: np.random.Generator, width: int, height: int, cfg: AugmentConfig) -> np.ndarray:
    """A 2x3 affine about the image centre (pixel-centre coordinates)."""
    s = rng.uniform(*cfg.scale)
    a = np.radians(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    t = rng.uniform(-cfg.shift, cfg.shift, 2) * np.array([width, height])
    R = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return np.concatenate([R, (c + t - R @ c)[:, None]], 1)


def apply_affine_points(M: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return uv @ M[:, :2].T + M[:, 2]


def augment_sample(rng: np.random.Generator, rgb: np.ndarray, mask: np.ndarray, uv: np.ndarray, cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Augment an RGB `(H, W, 3)` uint8 image, its robot mask `(H, W)` float and keypoints `uv (K, 2)`."""
    h, w = rgb.shape[:2]
    if rng.random() < cfg.p_geometric:
        M = random_affine(rng, w, h, cfg)
        fill = tuple(int(x) for x in rng.integers(0, 256, 3))
        rgb = cv2.warpAffine(rgb, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
        mask = cv2.warpAffine(mask, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        uv = apply_affine_points(M, uv)
    if rng.random() < cfg.p_cutout:
        for _ in range(int(rng.integers(1, 4))):
            ph = int(h * rng.uniform(*cfg.cutout_size))
            pw = int(w * rng.uniform(*cfg.cutout_size))
            y, x = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
            rgb = rgb.copy()
            rgb[y : y + ph, x : x + pw] = procedural_image(rng, pw, ph)
            mask = mask.copy()
            mask[y : y + ph, x : x + pw] = 0.0
    if rng.random() < cfg.p_photometric:
        rgb = degrade_image(rgb, rng, ImageConfig(p_jpeg=0.3))
    if rng.random() < cfg.p_grayscale:
        rgb = np.repeat(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None], 3, -1)
    return rgb, mask, uv
