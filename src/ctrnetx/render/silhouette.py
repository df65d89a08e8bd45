"""Differentiable robot silhouettes in plain torch (no pytorch3d / nvdiffrast needed).

Each mesh triangle is projected with the OpenCV camera; a pixel's signed distance to a triangle
is its Euclidean distance to the outline (negative inside). The silhouette's signed distance is
the minimum over triangles (a union), and the soft mask is `sigmoid(-d / tau)`, shifted to reach
0 at `5 tau` so that the per-triangle pixel windows keep it continuous.
Unlike SoftRas' `1 - prod(1 - p)`, the union does not swell with many overlapping faces.

Meshes are decimated (`mesh_cache`) so a Panda is a few thousand triangles; cost is
proportional to the pixels near each triangle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ctrnetx.geometry.intrinsics import project_points
from ctrnetx.render.mesh_cache import decimated_urdf
from ctrnetx.robot.mesh import load_mesh
from ctrnetx.robot.model import Robot
from ctrnetx.robot.urdf import parse_urdf


@dataclass
class SilhouetteSettings:
    max_faces_per_mesh: int = 300
    tau_px: float = 0.7  # softness of the edge, pixels
    near_m: float = 0.02
    cache_dir: str | None = None


class RobotMeshes:
    """Decimated link meshes of a robot as tensors: vertices in link frames, faces, link index."""

    def __init__(self, robot: Robot, settings: SilhouetteSettings | None = None, links: list[str] | None = None):
        s = settings or SilhouetteSettings()
        path = decimated_urdf(robot.urdf.source_path, s.cache_dir, s.max_faces_per_mesh)
        with open(path) as f:
            urdf = parse_urdf(f.read(), "/")
        verts, faces, link_of_vertex = [], [], []
        off = 0
        for ln in links or robot.link_names:
            for vm in urdf.links[ln].visuals:
                v, fc = load_mesh(vm.filename)
                v = (v * vm.scale) @ vm.T_link_mesh[:3, :3].T + vm.T_link_mesh[:3, 3]
                verts.append(v)
                faces.append(fc + off)
                link_of_vertex.append(np.full(len(v), robot.link_index(ln)))
                off += len(v)
        self.vertices = torch.tensor(np.concatenate(verts), dtype=torch.float64)  # (V, 3) in link frames
        self.faces = torch.tensor(np.concatenate(faces), dtype=torch.long)  # (F, 3)
        self.link_of_vertex = torch.tensor(np.concatenate(link_of_vertex), dtype=torch.long)  # (V,)

    def posed(self, T_base_link: torch.Tensor) -> torch.Tensor:
        """Vertices in the base frame `(B, V, 3)` for link poses `(B, L, 4, 4)`."""
        T = T_base_link[:, self.link_of_vertex]  # (B, V, 4, 4)
        v = self.vertices.to(T.dtype)
        return (T[..., :3, :3] @ v.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]


def _pairs(tri_px: np.ndarray, valid: np.ndarray, height: int, width: int, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(face, pixel) index pairs where the pixel lies in the face's bounding box plus `margin`."""
    lo = np.floor(tri_px.min(1) - margin).astype(np.int64)
    hi = np.ceil(tri_px.max(1) + margin).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    ok = np.flatnonzero(valid & (hi[:, 0] >= lo[:, 0]) & (hi[:, 1] >= lo[:, 1]))
    w = hi[ok, 0] - lo[ok, 0] + 1
    h = hi[ok, 1] - lo[ok, 1] + 1
    counts = w * h
    if counts.sum() == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    face = np.repeat(ok, counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    wr = np.repeat(w, counts)
    x = np.repeat(lo[ok, 0], counts) + k % wr
    y = np.repeat(lo[ok, 1], counts) + k // wr
    return face, y * width + x


def soft_silhouette(vertices_cam: torch.Tensor, faces: torch.Tensor, K: torch.Tensor, height: int, width: int, settings: SilhouetteSettings | None = None) -> torch.Tensor:
    """Soft masks `(B, H, W)` in [0, 1] from camera-frame vertices `(B, V, 3)` and faces `(F, 3)`.

    K `(3, 3)` or `(B, 3, 3)`; pixel centres at integer coordinates. Differentiable w.r.t. the
    vertices (hence the pose) and K. Only pixels within `5 tau` of a triangle's bounding box are
    evaluated for it; beyond that distance the soft mask is exactly 0.
    """
    s = settings or SilhouetteSettings()
    B = vertices_cam.shape[0]
    K = K.expand(B, 3, 3) if K.dim() == 2 else K
    z = vertices_cam[..., 2]
    zs = z.clamp_min(s.near_m)
    u = K[:, 0, 0, None] * vertices_cam[..., 0] / zs + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * vertices_cam[..., 1] / zs + K[:, 1, 2, None]
    uv = torch.stack([u, v], -1)  # (B, V, 2)
    tri = uv[:, faces]  # (B, F, 3, 2)
    a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    area = (b - a)[..., 0] * (c - a)[..., 1] - (b - a)[..., 1] * (c - a)[..., 0]  # (B, F)
    valid = (z[:, faces] > s.near_m).all(-1) & (area.abs() > 1e-6)
    sign = torch.where(area >= 0, 1.0, -1.0).to(uv.dtype)
    # per face: unit outward normals n (B, F, 3, 2) and offsets c (B, F, 3): inside when n . p <= c
    verts = torch.stack([a, b, c], 2)  # (B, F, 3, 2)
    e = torch.roll(verts, -1, dims=2) - verts  # edges a->b, b->c, c->a
    n = torch.stack([e[..., 1], -e[..., 0]], -1) * sign[..., None, None]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    c_off = (n * verts).sum(-1)
    margin = 5 * s.tau_px
    floor = torch.sigmoid(torch.tensor(-margin / s.tau_px, dtype=uv.dtype))
    out = []
    for i in range(B):
        f_idx, p_idx = _pairs(tri[i].detach().cpu().numpy(), valid[i].cpu().numpy(), height, width, margin)
        f_t = torch.from_numpy(f_idx)
        p_t = torch.from_numpy(p_idx)
        pix = torch.stack([(p_t % width).to(uv.dtype), (p_t // width).to(uv.dtype)], -1)[:, None, :]  # (N, 1, 2)
        p0, ed = verts[i, f_t], e[i, f_t]  # (N, 3, 2)
        t = ((pix - p0) * ed).sum(-1) / (ed * ed).sum(-1).clamp_min(1e-12)  # (N, 3) position along each edge
        signed = (n[i, f_t] * pix).sum(-1) - c_off[i, f_t]  # (N, 3) signed distance to each edge's line
        ends = (pix - (p0 + t.clamp(0, 1)[..., None] * ed)).norm(dim=-1)  # (N, 3) distance to each segment
        k = ends.argmin(-1, keepdim=True)  # nearest edge
        inside = (signed <= 0).all(-1)
        # exact signed distance to the outline: along an edge it is that edge's (smooth) line distance
        t_k = t.gather(1, k)[:, 0]
        along = (t_k > 0) & (t_k < 1)
        dist_k = ends.gather(1, k)[:, 0]
        d = torch.where(along, signed.gather(1, k)[:, 0], torch.where(inside, -dist_k, dist_k))
        best = torch.full((height * width,), 1e4, dtype=uv.dtype)
        if len(d):
            best = best.scatter_reduce(0, p_t, d, reduce="amin", include_self=True)
        # shifted so the mask reaches exactly 0 at `margin`: continuous where the window ends
        occ = ((torch.sigmoid(-best / s.tau_px) - floor) / (1 - floor)).clamp_min(0)
        out.append(occ.view(height, width))
    return torch.stack(out)


def render_silhouette(robot: Robot, meshes: RobotMeshes, q: torch.Tensor, T_cam_base: torch.Tensor, K: torch.Tensor, height: int, width: int, settings: SilhouetteSettings | None = None) -> torch.Tensor:
    """Soft robot masks `(B, H, W)` at joints `q (B, J)` seen from `T_cam_base` `(4, 4)` or `(B, 4, 4)`."""
    T_base_link = robot.forward_kinematics(q)
    vb = meshes.posed(T_base_link.to(T_cam_base.dtype))
    T = T_cam_base.expand(vb.shape[0], 4, 4) if T_cam_base.dim() == 2 else T_cam_base
    vc = vb @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]
    return soft_silhouette(vc, meshes.faces, K.to(vc.dtype), height, width, settings)


def arm_links(robot: Robot) -> list[str]:
    """The robot's links without its mounted tool: what every installation shares."""
    return [ln for ln in robot.link_names if ln not in robot.tool_links]


def tool_zone(robot: Robot, q: torch.Tensor, T_cam_base: torch.Tensor, K: torch.Tensor, height: int, width: int, radius_m: float = 0.15) -> torch.Tensor:
    """Pixels `(B, H, W)` bool within `radius_m` (projected) of the flange: where an unknown tool
    may be. Empty when the robot has no `flange_link`."""
    B = q.shape[0]
    if not robot.flange_link:
        return torch.zeros(B, height, width, dtype=torch.bool)
    with torch.no_grad():
        T_bl = robot.forward_kinematics(q.double())[:, robot.link_index(robot.flange_link)]  # (B, 4, 4)
        p = (T_cam_base.double() @ T_bl)[:, :3, 3]  # (B, 3) camera frame
        z = p[:, 2].clamp_min(1e-3)
        uv = project_points(torch.cat([p[:, :2], z[:, None]], -1)[:, None], K.double())[:, 0]  # (B, 2)
        u, v = uv[:, 0], uv[:, 1]
        r = K[0, 0].double() * radius_m / z
        ys = torch.arange(height, dtype=torch.float64)[None, :, None]
        xs = torch.arange(width, dtype=torch.float64)[None, None, :]
        zone = (xs - u[:, None, None]) ** 2 + (ys - v[:, None, None]) ** 2 <= (r[:, None, None]) ** 2
        return zone & (p[:, 2] > 1e-3)[:, None, None]


def silhouette_loss(sil: torch.Tensor, target: torch.Tensor, zone: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared difference of a rendered silhouette and a target mask `(B, H, W)`; inside
    `zone` (the tool's region) only silhouette beyond the target counts, so whatever tool is
    mounted is neither required nor penalised."""
    d = (sil - target) ** 2
    if zone is not None:
        d = torch.where(zone, torch.relu(sil - target) ** 2, d)
    return d.mean()
