"""Differentiable robot silhouettes in plain torch (no pytorch3d / nvdiffrast needed).

Each mesh triangle is projected with the OpenCV camera. A pixel's signed distance to the
silhouette is its distance to the nearest outline edge, negative where a triangle covers the pixel.
Outline edges border the mesh or separate faces that face opposite ways in the image (a fold);
edges between faces that face the same way lie inside and never count, so the mask depends on the
shape, not on how finely it is cut into triangles (a per-triangle distance left the inside of a
finely meshed robot at ~0.6). Outside, every outline edge counts (the nearest point of the union
lies on one: exact). Inside, only outline edges whose outer side no triangle covers (probed one
pixel out from the edge's middle) count, so a link seen in front of another does not dim it. The
soft mask is `sigmoid(-d / tau)`, rescaled to reach exactly 0 at `d = 5 tau` and 1 at
`d = -5 tau`, so that evaluating pixels in windows around the edges keeps it continuous. Coverage
itself is a hard test (no gradient); the gradient flows through the edge distances. Meshes are
assumed consistently wound (the Panda's are): an edge between faces wound against each other looks
like a fold; the probe keeps it from dimming the inside except within about a pixel of the
outline. Unlike SoftRas' `1 - prod(1 - p)`, the union does not swell with many overlapping faces.

Meshes are decimated (`mesh_cache`) so a Panda is a few thousand triangles; cost is
proportional to the pixels near each outline edge.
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
        # vertices at the same place of the same link are one vertex for adjacency (files repeat
        # them); faces without area (after welding) are dropped
        key = np.concatenate([np.round(self.vertices.numpy(), 6), self.link_of_vertex.numpy()[:, None]], 1)
        welded = np.unique(key, axis=0, return_inverse=True)[1].ravel()
        fw = welded[self.faces.numpy()]
        v = self.vertices.numpy()[self.faces.numpy()]
        area = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        keep = (fw[:, 0] != fw[:, 1]) & (fw[:, 1] != fw[:, 2]) & (fw[:, 2] != fw[:, 0]) & (area > 1e-12)
        self.faces = self.faces[torch.from_numpy(keep)]
        self.topology = mesh_topology(self.faces.numpy(), welded)

    def posed(self, T_base_link: torch.Tensor) -> torch.Tensor:
        """Vertices in the base frame `(B, V, 3)` for link poses `(B, L, 4, 4)`."""
        T = T_base_link[:, self.link_of_vertex]  # (B, V, 4, 4)
        v = self.vertices.to(T.dtype)
        return (T[..., :3, :3] @ v.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]


@dataclass
class MeshTopology:
    """Edges of a triangle mesh and the faces beside them, for finding its outline in an image."""

    edges: torch.Tensor  # (E, 2) vertex indices
    edge_faces: torch.Tensor  # (E, 2) the faces beside each edge; second -1 on a border (or where > 2 faces meet)
    edge_forward: torch.Tensor  # (E, 2) bool: that face's winding runs along the edge from its end 0 to end 1


def mesh_topology(faces: np.ndarray, vertex_ids: np.ndarray | None = None) -> MeshTopology:
    """Topology of faces `(F, 3)`; `vertex_ids (V,)` identifies repeated vertices (default: the
    indices themselves)."""
    ids = (np.arange(faces.max() + 1) if vertex_ids is None else vertex_ids)[faces]  # (F, 3)
    ends = np.stack([ids, np.roll(ids, -1, axis=1)], -1).reshape(-1, 2)  # (3F, 2), edge k of face f at 3f + k
    _, first, inv, counts = np.unique(np.sort(ends, 1), axis=0, return_index=True, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    edge_faces = np.full((len(counts), 2), -1, dtype=np.int64)
    edge_faces[:, 0] = order[starts] // 3
    two = counts == 2
    edge_faces[two, 1] = order[starts[two] + 1] // 3
    forward = np.ones((len(counts), 2), dtype=bool)  # the first face defines the edge's direction
    forward[two, 1] = ends[order[starts[two] + 1], 0] == ends[first[two], 0]
    raw = np.stack([faces, np.roll(faces, -1, axis=1)], -1).reshape(-1, 2)
    return MeshTopology(torch.from_numpy(raw[first]), torch.from_numpy(edge_faces), torch.from_numpy(forward))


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


def _coverage(tri: np.ndarray, valid: np.ndarray, height: int, width: int) -> np.ndarray:
    """Pixels `(H * W,)` bool whose centre lies in (or on the edge of) a valid triangle `(F, 3, 2)`."""
    f_idx, p_idx = _pairs(tri, valid, height, width, 0.0)
    covered = np.zeros(height * width, dtype=bool)
    if len(f_idx) == 0:
        return covered
    pix = np.stack([p_idx % width, p_idx // width], -1).astype(tri.dtype)  # (N, 2)
    t = tri[f_idx]  # (N, 3, 2)
    e = np.roll(t, -1, axis=1) - t
    cross = e[..., 0] * (pix[:, None, 1] - t[..., 1]) - e[..., 1] * (pix[:, None, 0] - t[..., 0])  # (N, 3)
    area = e[:, 0, 0] * (t[:, 2, 1] - t[:, 0, 1]) - e[:, 0, 1] * (t[:, 2, 0] - t[:, 0, 0])
    scale = np.linalg.norm(e, axis=-1)
    inside = ((cross * np.sign(area)[:, None]) >= -1e-7 * scale).all(-1)  # on a shared edge: inside both faces
    covered[p_idx[inside]] = True
    return covered


def soft_silhouette(
    vertices_cam: torch.Tensor, faces: torch.Tensor, K: torch.Tensor, height: int, width: int, settings: SilhouetteSettings | None = None, topology: MeshTopology | None = None
) -> torch.Tensor:
    """Soft masks `(B, H, W)` in [0, 1] from camera-frame vertices `(B, V, 3)` and faces `(F, 3)`.

    K `(3, 3)` or `(B, 3, 3)`; pixel centres at integer coordinates. Differentiable w.r.t. the
    vertices (hence the pose) and K. Only pixels within `5 tau` of an outline edge's bounding box
    are evaluated for it; beyond that the mask is exactly 0 outside and 1 inside. `topology`
    (`mesh_topology` of the faces) is built from `faces` when not given; pass it for meshes whose
    files repeat vertices.
    """
    s = settings or SilhouetteSettings()
    topo = topology or mesh_topology(faces.cpu().numpy())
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
    # outline edges: on a border, or between a drawn face and one that is not drawn or faces the other way
    f0, f1 = topo.edge_faces[:, 0], topo.edge_faces[:, 1]
    f1c = f1.clamp_min(0)
    two = (f1 >= 0)[None]
    inner = two & valid[:, f0] & valid[:, f1c] & (sign[:, f0] == sign[:, f1c])
    outline = (valid[:, f0] | (two & valid[:, f1c])) & ~inner  # (B, E)
    # each outline edge's inner side is that of a drawn face beside it (at a fold both lie on one side)
    use_f1 = (~valid[:, f0]).long()  # (B, E)
    face_e = topo.edge_faces[torch.arange(len(f0))[None], use_f1]  # (B, E)
    sign_e = sign[torch.arange(B)[:, None], face_e]  # (B, E)
    seg = uv[:, topo.edges]  # (B, E, 2, 2) end points
    sd = seg[:, :, 1] - seg[:, :, 0]
    length = sd.norm(dim=-1).clamp_min(1e-9)
    # unit normal pointing away from the drawn face (outward), for the edge running from end 0 to end 1
    runs_forward = topo.edge_forward[torch.arange(len(f0))[None], use_f1].to(uv.dtype) * 2 - 1  # (B, E)
    normal = torch.stack([sd[..., 1], -sd[..., 0]], -1) / length[..., None] * (sign_e * runs_forward)[..., None]
    margin = 5 * s.tau_px
    floor = torch.sigmoid(torch.tensor(-margin / s.tau_px, dtype=uv.dtype))
    out = []
    for i in range(B):
        covered = torch.from_numpy(_coverage(tri[i].detach().cpu().numpy(), valid[i].cpu().numpy(), height, width))
        with torch.no_grad():  # is the outer side of the edge open? (one pixel out from its middle)
            probe = (seg[i, :, 0] + seg[i, :, 1]) / 2 + normal[i]
            pu, pv = probe[:, 0].round().long(), probe[:, 1].round().long()
            in_img = (pu >= 0) & (pu < width) & (pv >= 0) & (pv < height)
            open_side = ~in_img | ~covered[pv.clamp(0, height - 1) * width + pu.clamp(0, width - 1)]
        e_idx, q_idx = _pairs(seg[i].detach().cpu().numpy(), outline[i].cpu().numpy(), height, width, margin)
        e_t, q_t = torch.from_numpy(e_idx), torch.from_numpy(q_idx)
        q = torch.stack([(q_t % width).to(uv.dtype), (q_t // width).to(uv.dtype)], -1)  # (M, 2)
        s0, d0 = seg[i, e_t, 0], sd[i, e_t]
        te = ((q - s0) * d0).sum(-1) / (d0 * d0).sum(-1).clamp_min(1e-12)
        beyond = ((q - s0) * normal[i, e_t]).sum(-1)  # signed distance to the edge's line, > 0 outward
        ends = (q - (s0 + te.clamp(0, 1)[:, None] * d0)).norm(dim=-1)
        along = (te > 0) & (te < 1)
        cov = covered[q_t]
        # unsigned distance; on the edge's line the branch is chosen by coverage, so it is smooth there
        dist = torch.where(along, torch.where(cov, -beyond, beyond), ends)
        dist = torch.where(along & (dist < 0), -dist, dist)
        to_any = torch.full((height * width,), 1e4, dtype=uv.dtype)
        to_open = torch.full((height * width,), 1e4, dtype=uv.dtype)
        if len(dist):
            to_any = to_any.scatter_reduce(0, q_t, dist, reduce="amin", include_self=True)
            o = open_side[e_t]
            to_open = to_open.scatter_reduce(0, q_t[o], dist[o], reduce="amin", include_self=True)
        d = torch.where(covered, -to_open, to_any)
        # rescaled so the mask is exactly 0 at `margin` outside and 1 at `margin` inside
        occ = ((torch.sigmoid(-d / s.tau_px) - floor) / (1 - 2 * floor)).clamp(0, 1)
        out.append(occ.view(height, width))
    return torch.stack(out)


def render_silhouette(robot: Robot, meshes: RobotMeshes, q: torch.Tensor, T_cam_base: torch.Tensor, K: torch.Tensor, height: int, width: int, settings: SilhouetteSettings | None = None) -> torch.Tensor:
    """Soft robot masks `(B, H, W)` at joints `q (B, J)` seen from `T_cam_base` `(4, 4)` or `(B, 4, 4)`."""
    T_base_link = robot.forward_kinematics(q)
    vb = meshes.posed(T_base_link.to(T_cam_base.dtype))
    T = T_cam_base.expand(vb.shape[0], 4, 4) if T_cam_base.dim() == 2 else T_cam_base
    vc = vb @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]
    return soft_silhouette(vc, meshes.faces, K.to(vc.dtype), height, width, settings, meshes.topology)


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
