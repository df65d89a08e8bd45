"""Pinhole camera intrinsics and projection in the OpenCV convention.

Camera frame: +x right, +y down, +z forward (m). Pixel (u, v) = (column, row); integer
coordinates are pixel centres, so an image of width W spans u in [-0.5, W - 0.5].
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import torch

from ctrnetx.errors import InputError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"camera intrinsics contain NaN or infinity: {values}; fix the K matrix")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}; fix the K matrix")
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def K_tensor(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.tensor(self.K, dtype=dtype)

    @classmethod
    def from_K(cls, K, width: int, height: int) -> "Intrinsics":
        """From a 3x3 matrix (nested list or array); rejects skew and a malformed last row."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"K must be a 3x3 matrix, got shape {K.shape}")
        if not np.all(np.isfinite(K)):
            raise InputError("K contains NaN or infinity; fix the camera matrix")
        if abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]):
            raise InputError(f"K must look like [[fx,0,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, sx: float, sy: float | None = None) -> "Intrinsics":
        """Intrinsics of the image resized by (sx, sy), e.g. 0.5 halves the resolution.

        With pixel centres at integer coordinates, u' = sx * (u + 0.5) - 0.5, so the principal point
        maps the same way. The new size is the rounded scaled size.
        """
        sy = sx if sy is None else sy
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            sx * (self.cx + 0.5) - 0.5,
            sy * (self.cy + 0.5) - 0.5,
            int(round(self.width * sx)),
            int(round(self.height * sy)),
        )

    def resized(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics after resizing the image to exactly `width` x `height` pixels."""
        out = self.scaled(width / self.width, height / self.height)
        return Intrinsics(out.fx, out.fy, out.cx, out.cy, int(width), int(height))

    def cropped(self, left: int, top: int, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the crop whose top-left pixel is (left, top) in this image."""
        return Intrinsics(self.fx, self.fy, self.cx - left, self.cy - top, int(width), int(height))

    def to_json(self) -> dict:
        return {"K": self.K.tolist(), "width": self.width, "height": self.height}

    @classmethod
    def from_json_file(cls, path) -> "Intrinsics":
        try:
            with open(path) as f:
                d = json.load(f)
        except FileNotFoundError:
            raise InputError(f"camera file not found: {path}; write camera.json with K, width, height") from None
        except json.JSONDecodeError as e:
            raise InputError(f"camera file {path} is not valid JSON ({e.msg} at line {e.lineno})") from None
        missing = [k for k in ("K", "width", "height") if k not in d]
        if missing:
            raise InputError(f"camera file {path} lacks {', '.join(missing)}; it needs K, width and height")
        return cls.from_K(d["K"], d["width"], d["height"])


def in_image(uv, width: int, height: int, z=None, min_depth: float = 0.0):
    """Which pixel coordinates `uv (..., 2)` fall inside a `width` x `height` image (u in
    [-0.5, W - 0.5), v likewise); with depths `z (...)`, also in front of the camera (z > min_depth).
    numpy arrays or torch tensors."""
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < height - 0.5)
    return inside if z is None else inside & (z > min_depth)


def rescale_pixels(uv, sx: float, sy: float):
    """Pixel coordinates `uv (..., 2)` after resizing the image by `(sx, sy)`, pixel centres at
    integers: `(uv + 0.5) * s - 0.5`. numpy arrays or torch tensors (dtype kept)."""
    if isinstance(uv, torch.Tensor):
        scale = torch.tensor([sx, sy], dtype=uv.dtype, device=uv.device)
    else:
        uv = np.asarray(uv)
        scale = np.array([sx, sy], dtype=uv.dtype if uv.dtype.kind == "f" else np.float64)
    return (uv + 0.5) * scale - 0.5


def project_points(p_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Project camera-frame points `(..., N, 3)` (m) with K `(..., 3, 3)` to pixels `(..., N, 2)`.

    Points at or behind the camera (z <= 1e-9) give non-finite pixels; check `p_cam[..., 2] > 0`.
    """
    z = p_cam[..., 2:3]
    xy = p_cam[..., :2] / z
    fx = K[..., 0, 0].unsqueeze(-1)
    fy = K[..., 1, 1].unsqueeze(-1)
    cx = K[..., 0, 2].unsqueeze(-1)
    cy = K[..., 1, 2].unsqueeze(-1)
    return torch.stack([fx * xy[..., 0] + cx, fy * xy[..., 1] + cy], -1)


def unproject_points(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixels `(..., N, 2)` at depths `(..., N)` (m, along +z) -> camera-frame points `(..., N, 3)`."""
    fx = K[..., 0, 0].unsqueeze(-1)
    fy = K[..., 1, 1].unsqueeze(-1)
    cx = K[..., 0, 2].unsqueeze(-1)
    cy = K[..., 1, 2].unsqueeze(-1)
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    return torch.stack([x, y, depth], -1)


def project_with_depth(T: np.ndarray, K: np.ndarray, p: np.ndarray, dist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pixels `(..., 2)` and camera depths `(...,)` m of base-frame points `p (..., 3)` m under
    `T (4, 4)` (camera <- base), `K (3, 3)` and OpenCV distortion `dist` (4, 5, 8, 12 or 14
    coefficients, or None). The one numpy projection the pipeline uses, so that PnP, re-selection,
    reprojection errors, pseudo-labels and overlays agree on the lens."""
    c = np.asarray(p, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    z = c[..., 2]
    if dist is not None and np.any(np.asarray(dist) != 0):
        import cv2

        flat = np.ascontiguousarray(c.reshape(-1, 1, 3))
        uv = cv2.projectPoints(flat, np.zeros(3), np.zeros(3), np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64))[0]
        return uv.reshape(c.shape[:-1] + (2,)), z
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * c[..., 0] / z + K[0, 2], K[1, 1] * c[..., 1] / z + K[1, 2]], -1)
    return uv, z
