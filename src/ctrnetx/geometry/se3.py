"""Rigid transforms as 4x4 matrices, batched, in torch.

Convention: `T_a_b` maps points from frame b into frame a, `p_a = T_a_b @ p_b`, so
`T_a_c = compose(T_a_b, T_b_c)`. Quaternions are (w, x, y, z) with w >= 0 returned.
All functions accept any leading batch shape `(..., 4, 4)` and keep dtype and device.
"""

from __future__ import annotations

import torch


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Build `(..., 4, 4)` transforms from rotations `(..., 3, 3)` and translations `(..., 3)` (m)."""
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def compose(T_a_b: torch.Tensor, T_b_c: torch.Tensor) -> torch.Tensor:
    """`T_a_c = T_a_b @ T_b_c`, broadcasting leading dimensions."""
    return T_a_b @ T_b_c


def inverse(T_a_b: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid transform, `(..., 4, 4) -> (..., 4, 4)` (`T_b_a`), using R^T."""
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return make_transform(Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1))


def transform_points(T_a_b: torch.Tensor, p_b: torch.Tensor) -> torch.Tensor:
    """Map points `(..., N, 3)` in frame b to frame a with `T_a_b` `(..., 4, 4)`."""
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    return p_b @ R.transpose(-1, -2) + t.unsqueeze(-2)


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices `(..., 3, 3)` of vectors `(..., 3)`: `skew(a) @ b == a x b`."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        -2,
    )


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vectors `(..., 3)` (axis * angle, rad) -> rotations `(..., 3, 3)`.

    Smooth (and differentiable) at zero through a Taylor expansion of the coefficients.
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True).unsqueeze(-1)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    K = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand(K.shape)
    return eye + a * K + b * (K @ K)


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Rotations `(..., 3, 3)` -> unit quaternions `(..., 4)` as (w, x, y, z), w >= 0."""
    m = R
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate solutions; take the numerically best-conditioned one per element.
    cands = torch.stack(
        [
            torch.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
        ],
        -2,
    )
    diag = torch.stack([1 + trace, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternions `(..., 4)` (w, x, y, z; normalised here) -> rotations `(..., 3, 3)`."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotations `(..., 3, 3)` -> rotation vectors `(..., 3)` with angle in [0, pi] (via quaternions)."""
    q = matrix_to_quaternion(R)
    w = q[..., :1].clamp(-1.0, 1.0)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, w)
    scale = torch.where(s > 1e-8, angle / s.clamp_min(1e-12), 2.0 / w.clamp_min(1e-12))
    return v * scale


def rotation_angle_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations `(..., 3, 3)`, in degrees `(...)`."""
    R = R_a.transpose(-1, -2) @ R_b
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos))


def rpy_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """URDF roll-pitch-yaw `(..., 3)` (rad, fixed axes x then y then z) -> `(..., 3, 3)` = Rz Ry Rx."""
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = torch.cos(r), torch.sin(r), torch.cos(p), torch.sin(p), torch.cos(y), torch.sin(y)
    return torch.stack(
        [
            torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            torch.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )


