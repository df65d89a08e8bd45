"""A table top drawn into rendered frames in numpy: a horizontal, textured square under the robot.

TinyRenderer's cost grows with the pixels a shape covers and a table covers much of a frame, so
the table is ray-cast here instead of rendered: exact geometry (every pixel's ray meets the plane
`z = height` of the base frame), a depth test against the render, shading from the scene's light
(ambient, Lambert, Blinn-Phong highlight) and, when the light casts shadows, the shadow of the
robot's meshes projected onto the plane along the light direction.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from ctrnetx.geometry.intrinsics import Intrinsics
from ctrnetx.render.synthetic import OTHER_OBJECT, Light, Rendered


@dataclass
class Table:
    """A square table top. `colour` is RGB in [0, 1]; `texture (h, w, 3)` uint8 RGB or None."""

    height_m: float  # z of the top surface in the base frame
    centre_xy: tuple[float, float]
    half_size_m: float = 1.0
    yaw_rad: float = 0.0
    colour: tuple[float, float, float] = (0.6, 0.6, 0.6)
    texture: np.ndarray | None = None
    tile_m: float = 0.5  # side of one texture repeat on the table
    shininess: float = 16.0
    shadow_strength: float = 0.6  # fraction of the direct light that a shadow removes

    @functools.cached_property
    def tiled_texture(self) -> np.ndarray | None:
        """The texture repeated over the whole table (one image: warping it needs no wrap-around)."""
        if self.texture is None:
            return None
        n = int(np.ceil(2 * self.half_size_m / self.tile_m)) + 1
        return np.tile(self.texture, (n, n, 1))


def hit_table(table: Table, intr: Intrinsics, T_cam_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel's ray meets the table.

    Returns `mask (H, W)` bool and the camera depth `(H, W)` float32 (m, inf off the table).
    """
    R = T_cam_base[:3, :3].astype(np.float32)
    eye = (-T_cam_base[:3, :3].T @ T_cam_base[:3, 3]).astype(np.float32)
    x = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    y = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)

    def ray(i: int) -> np.ndarray:  # base-frame component i of each pixel's ray (camera z = 1)
        return y[:, None] * R[1, i] + (x[None, :] * R[0, i] + R[2, i])

    with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to the plane give inf / nan: not hits
        depth = (np.float32(table.height_m) - eye[2]) / ray(2)
        c, s = np.float32(np.cos(table.yaw_rad)), np.float32(np.sin(table.yaw_rad))
        px = eye[0] - np.float32(table.centre_xy[0]) + depth * ray(0)
        py = eye[1] - np.float32(table.centre_xy[1]) + depth * ray(1)
        half = np.float32(table.half_size_m)
        mask = (depth > 0) & (np.abs(c * px + s * py) < half) & (np.abs(c * py - s * px) < half)
    return mask, np.where(mask, depth, np.float32(np.inf))


def shadow_on_table(table: Table, light: Light, intr: Intrinsics, T_cam_base: np.ndarray, vertices_base: np.ndarray, groups: list[np.ndarray]) -> np.ndarray:
    """`(H, W)` uint8 mask (255 = shadow) of the robot's shadow on the table plane, in the image.

    Each group of `vertices_base (V, 3)` (index arrays, one per link) is slid along the light
    direction onto the plane and projected; its shadow is the convex hull of those points (the
    links are blob-shaped, and the shadow is softened afterwards).
    """
    out = np.zeros((intr.height, intr.width), np.uint8)
    d = np.asarray(light.direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    if d[2] <= 1e-3:
        return out
    above = np.maximum(vertices_base[:, 2] - table.height_m, 0.0)
    flat = vertices_base - (above / d[2])[:, None] * d  # slide each vertex down the light ray
    flat[:, 2] = table.height_m
    p = flat @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    limit = 8 * max(intr.width, intr.height)
    for idx in groups:
        q = p[idx]
        if len(q) < 3 or np.any(q[:, 2] < 1e-3):  # a shadow reaching behind the camera: leave it out
            continue
        uv = np.stack([intr.fx * q[:, 0] / q[:, 2] + intr.cx, intr.fy * q[:, 1] / q[:, 2] + intr.cy], -1)
        if np.abs(uv).max() > limit:
            continue
        hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 255, lineType=cv2.LINE_8, shift=4)
    return out


def _texture_map(table: Table, intr: Intrinsics, T_cam_base: np.ndarray, texture_shape: tuple[int, int]) -> np.ndarray:
    """3x3 homography from image pixels to texel coordinates of the tiled texture.

    The plane `z = h` maps to the image by `K [r1 r2 h r3 + t]`; its inverse gives base-frame
    `(x, y)`, then the table's own frame (centre, yaw) and the texture tile.
    """
    R, t = T_cam_base[:3, :3], T_cam_base[:3, 3]
    H_pix_plane = intr.K @ np.stack([R[:, 0], R[:, 1], table.height_m * R[:, 2] + t], 1)
    c, s = np.cos(table.yaw_rad), np.sin(table.yaw_rad)
    to_local = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0, -table.centre_xy[0]], [0, 1.0, -table.centre_xy[1]], [0, 0, 1.0]])
    th, tw = texture_shape
    corner = np.array([[1.0, 0, table.half_size_m], [0, 1.0, table.half_size_m], [0, 0, 1.0]])  # texel (0, 0) at a corner
    to_texel = np.diag([tw / table.tile_m, th / table.tile_m, 1.0]) @ corner
    return to_texel @ to_local @ np.linalg.inv(H_pix_plane)


def _shading(table: Table, light: Light, intr: Intrinsics, T_cam_base: np.ndarray, step: int = 8) -> np.ndarray:
    """Direct light on the table per pixel `(H, W)` float32: Lambert plus a Blinn-Phong highlight,
    evaluated on a coarse grid (it varies smoothly over a plane) and upsampled."""
    R = T_cam_base[:3, :3]
    eye = -R.T @ T_cam_base[:3, 3]
    u = np.arange(0, intr.width + step, step, dtype=np.float64)
    v = np.arange(0, intr.height + step, step, dtype=np.float64)
    rays = np.stack(np.broadcast_arrays((u[None, :] - intr.cx) / intr.fx, (v[:, None] - intr.cy) / intr.fy, 1.0), -1) @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (table.height_m - eye[2]) / rays[..., 2]
    to_camera = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    to_light = np.asarray(light.direction, np.float64)
    to_light = to_light / np.linalg.norm(to_light)
    half = to_camera + to_light
    n_dot_h = np.clip(half[..., 2] / np.maximum(np.linalg.norm(half, axis=-1), 1e-9), 0, 1)
    direct = light.diffuse * max(float(to_light[2]), 0.0) + light.specular * n_dot_h**table.shininess
    direct = np.where(depth > 0, direct, 0.0).astype(np.float32)
    full = cv2.resize(direct, (len(u) * step, len(v) * step), interpolation=cv2.INTER_LINEAR)
    off = step // 2  # coarse samples sit at multiples of step; resize puts them at cell centres
    return np.ascontiguousarray(full[off : off + intr.height, off : off + intr.width])


def draw_table(table: Table, light: Light, intr: Intrinsics, T_cam_base: np.ndarray, frame: Rendered, shadow: np.ndarray | None = None, blur_px: float = 1.0) -> Rendered:
    """Composite the table into a rendered frame (RGB with its background already in place), in place.

    Table pixels in front of everything rendered become `OTHER_OBJECT` in the segmentation and
    take the table's depth, so keypoint occlusion and masks stay exact. `shadow (H, W)` uint8 from
    `shadow_on_table`, softened by `blur_px`.
    """
    mask, depth = hit_table(table, intr, T_cam_base)
    mask &= depth < frame.depth
    if not mask.any():
        return frame
    size = (intr.width, intr.height)
    albedo = np.asarray(table.colour, np.float32) * np.asarray(light.color, np.float32)
    direct = _shading(table, light, intr, T_cam_base)
    if shadow is not None:
        soft = cv2.GaussianBlur(shadow, (0, 0), blur_px) if blur_px > 0 else shadow
        direct *= 1 - np.float32(table.shadow_strength / 255.0) * soft.astype(np.float32)
    shade = cv2.merge([direct + np.float32(light.ambient)] * 3) * albedo  # (H, W, 3)
    if table.texture is not None:
        M = _texture_map(table, intr, T_cam_base, table.texture.shape[:2])
        tex = cv2.warpPerspective(table.tiled_texture, M, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT)
        shaded = cv2.multiply(tex, shade, dtype=cv2.CV_8U)  # saturating
    else:
        shaded = cv2.convertScaleAbs(shade, alpha=255.0)
    cv2.copyTo(shaded, mask.view(np.uint8), frame.rgb)
    frame.seg[mask] = OTHER_OBJECT
    np.copyto(frame.depth, depth, where=mask)
    return frame
