"""Minimal triangle-mesh loading (OBJ, STL) and surface sampling, in numpy.

Meshes are returned as `vertices (V, 3)` float64 in the mesh's own units and `faces (F, 3)` int64.
"""

from __future__ import annotations

import os
import struct
from functools import lru_cache

import numpy as np

from ctrnetx.errors import InputError


def _load_obj(path: str) -> tuple[np.ndarray, np.ndarray]:
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    with open(path, errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = []
                for tok in line.split()[1:]:
                    i = int(tok.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                for k in range(1, len(idx) - 1):  # fan triangulation
                    faces.append([idx[0], idx[k], idx[k + 1]])
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def _load_stl(path: str) -> tuple[np.ndarray, np.ndarray]:
    with open(path, "rb") as f:
        data = f.read()
    if len(data) >= 84:
        (n,) = struct.unpack("<I", data[80:84])
        if 84 + 50 * n == len(data):
            rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), count=n, offset=84)
            tri = rec["v"].astype(np.float64).reshape(-1, 3)
            return tri, np.arange(len(tri), dtype=np.int64).reshape(-1, 3)
    text = data.decode(errors="replace")
    pts = [[float(x) for x in ln.split()[1:4]] for ln in text.splitlines() if ln.strip().startswith("vertex")]
    tri = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    return tri, np.arange(len(tri), dtype=np.int64).reshape(-1, 3)


@lru_cache(maxsize=64)
def load_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Load an OBJ or STL file. Raises `InputError` for a missing file or another format."""
    if not os.path.exists(path):
        raise InputError(f"mesh file not found: {path}; check the URDF's mesh paths")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".obj":
        v, f = _load_obj(path)
    elif ext == ".stl":
        v, f = _load_stl(path)
    else:
        raise InputError(f"mesh format '{ext}' is not supported ({path}); convert it to .obj or .stl")
    if len(v) == 0 or len(f) == 0:
        raise InputError(f"mesh file {path} has no triangles")
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0, candidates: int = 2000) -> np.ndarray:
    """`n` well-spread points on a mesh surface `(n, 3)`: area-weighted samples, then farthest-point selection."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 0:
        raise InputError("cannot sample keypoints on a mesh with zero area")
    pick = rng.choice(len(tri), size=candidates, p=area / area.sum())
    r1, r2 = rng.random(candidates), rng.random(candidates)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * tri[pick, 0] + (s * (1 - r2))[:, None] * tri[pick, 1] + (s * r2)[:, None] * tri[pick, 2]
    chosen = [int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(1, n):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[i], axis=1))
    return pts[chosen]


def link_mesh(visuals) -> tuple[np.ndarray, np.ndarray] | None:
    """A link's visual meshes (`VisualMesh` list) merged into one mesh in the link frame:
    `vertices (V, 3)` m and `faces (F, 3)`; None for a link without meshes."""
    verts, faces, off = [], [], 0
    for vm in visuals:
        v, f = load_mesh(vm.filename)
        verts.append((v * vm.scale) @ vm.T_link_mesh[:3, :3].T + vm.T_link_mesh[:3, 3])
        faces.append(f + off)
        off += len(v)
    return (np.concatenate(verts), np.concatenate(faces)) if verts else None


def surface_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted centroid `(3,)` of a triangle mesh's surface (same units as `vertices`)."""
    tri = vertices[faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 0:
        return vertices.mean(0)
    return (tri.mean(1) * area[:, None]).sum(0) / area.sum()


def surface_normals_at(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, tolerance: float = 0.004) -> np.ndarray:
    """Outward unit normals `(N, 3)` of the mesh surface at `points (N, 3)` (mesh units): the
    normal of the face the point lies on (within `tolerance` of the face's plane, inside its
    bounding circle; the nearest plane wins), NaN rows for points on no face (not on the surface).
    Assumes counter-clockwise (outward) winding."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1)
    ok = length > 0
    tri, normal = tri[ok], cross[ok] / length[ok, None]
    centroid = tri.mean(1)
    reach = np.linalg.norm(tri - centroid[:, None], axis=-1).max(1) + tolerance
    out = np.full((len(points), 3), np.nan)
    for i, p in enumerate(np.asarray(points, dtype=np.float64)):
        plane = np.abs(((p - tri[:, 0]) * normal).sum(1))
        cand = (plane < tolerance) & (np.linalg.norm(centroid - p, axis=1) < reach)
        if cand.any():
            out[i] = normal[np.nonzero(cand)[0][np.argmin(plane[cand])]]
    return out
