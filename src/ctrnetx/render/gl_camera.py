"""The one place where OpenCV intrinsics / extrinsics become OpenGL matrices (for pybullet).

OpenCV camera: +x right, +y down, +z forward, integer pixel coordinates at pixel centres.
OpenGL camera: +x right, +y up, looking down -z; NDC [-1, 1] spans the image's outer pixel edges.
`tests/test_render.py` checks that a rendered square lands where `project_points` says (< 0.1 px).
"""

from __future__ import annotations

import numpy as np

from ctrnetx.geometry.intrinsics import Intrinsics

# OpenCV camera frame -> OpenGL camera frame (flip y and z).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


# pybullet's TinyRenderer covers pixel (u, v) when the point (u - 0.5, v + 0.5) of the ideal
# image is inside a triangle (it samples pixel corners, with y flipped). Shifting the principal
# point by this offset makes its output follow the pixel-centre convention (measured, see tests).
TINY_RENDERER_OFFSET_PX = (-0.5, 0.5)


def gl_projection(intr: Intrinsics, near: float, far: float, offset_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """4x4 OpenGL projection (row-major) reproducing `u = fx x/z + cx`, `v = fy y/z + cy`.

    `offset_px` shifts the principal point for a rasteriser that samples elsewhere than pixel
    centres (pybullet's TinyRenderer: `TINY_RENDERER_OFFSET_PX`).
    """
    W, H = intr.width, intr.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intr.fx / W
    P[0, 2] = 1.0 - 2.0 * (intr.cx + offset_px[0] + 0.5) / W
    P[1, 1] = 2.0 * intr.fy / H
    P[1, 2] = 2.0 * (intr.cy + offset_px[1] + 0.5) / H - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def gl_view(T_cam_world: np.ndarray) -> np.ndarray:
    """4x4 OpenGL view matrix (row-major) from an OpenCV `T_cam_world`."""
    return CV_TO_GL @ np.asarray(T_cam_world, dtype=np.float64)


def to_pybullet(M: np.ndarray) -> list[float]:
    """Row-major 4x4 -> the column-major flat list pybullet expects."""
    return np.asarray(M, dtype=np.float64).T.reshape(-1).tolist()


def depth_from_buffer(zbuf: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer values in [0, 1] -> metric depth along +z (m)."""
    return far * near / (far - (far - near) * zbuf)
