"""Differentiable PnP: an unrolled, weighted Gauss-Newton in torch (batched).

Start from a pose (e.g. the OpenCV solution, detached) and take `iterations` damped Gauss-Newton
steps on the weighted reprojection error; gradients flow to the 2D keypoints, the weights and K
through the unrolled steps, which is what self-training needs to push keypoints towards poses
whose silhouettes match.

Shapes: points_3d `(B, N, 3)` (object frame, m), points_2d `(B, N, 2)` px, weights `(B, N)`,
K `(B, 3, 3)`, T_init `(B, 4, 4)` -> T_cam_obj `(B, 4, 4)`.
"""

from __future__ import annotations

import torch

from ctrnetx.geometry.se3 import axis_angle_to_matrix, make_transform, skew


def reprojection_residuals(T: torch.Tensor, points_3d: torch.Tensor, points_2d: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Residuals `(B, N, 2)` (projected - observed, px) and their Jacobian `(B, N, 2, 6)` with
    respect to a left perturbation (rotation vector, translation) of `T`."""
    pc = points_3d @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2].clamp_min(1e-6)
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    u = fx * x / z + K[:, 0, 2, None]
    v = fy * y / z + K[:, 1, 2, None]
    r = torch.stack([u, v], -1) - points_2d
    zero = torch.zeros_like(z)
    d_proj = torch.stack([torch.stack([fx / z, zero, -fx * x / z**2], -1), torch.stack([zero, fy / z, -fy * y / z**2], -1)], -2)  # (B, N, 2, 3)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand(pc.shape[:-1] + (3, 3))
    d_pc = torch.cat([-skew(pc), eye], -1)  # (B, N, 3, 6)
    return r, d_proj @ d_pc


def gauss_newton_pnp(points_3d, points_2d, weights, K, T_init, iterations: int = 10, damping: float = 1e-6) -> torch.Tensor:
    """Refine `T_init` by weighted Gauss-Newton; differentiable (see the module docstring)."""
    T = T_init
    for _ in range(iterations):
        r, J = reprojection_residuals(T, points_3d, points_2d, K)
        w = weights[..., None, None]
        H = (J.transpose(-1, -2) @ (w * J)).sum(1)  # (B, 6, 6)
        g = (J.transpose(-1, -2) @ (w * r[..., None])).sum(1)[..., 0]  # (B, 6)
        H = H + damping * torch.eye(6, dtype=H.dtype, device=H.device)
        delta = -torch.linalg.solve(H, g)
        D = make_transform(axis_angle_to_matrix(delta[:, :3]), delta[:, 3:])
        T = D @ T
    return T
