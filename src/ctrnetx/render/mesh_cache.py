"""Decimated copies of a robot's visual meshes, for fast rendering.

TinyRenderer's cost follows the triangle count, and the Panda's visual meshes carry ~130k
triangles. `decimated_urdf` writes, once per (URDF, face budget), a copy of the URDF whose OBJ
meshes are simplified per material group; texture coordinates are carried over from the nearest
original vertex, so textured materials keep their colours.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile

import numpy as np

from ctrnetx.robot.urdf import resolve_mesh_path


_FORMAT = "4"  # bump when the written meshes change, so old caches are not reused (2: vertex normals, 4: triangle soups welded)


def _parse_obj_groups(path: str):
    """-> vertices (V,3), uvs (T,2) or None, mtllib line or None, [(material, faces_v (F,3), faces_t (F,3) or None)]."""
    verts, uvs, groups = [], [], []
    mtllib, current = None, [None, [], []]
    with open(path, errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("vt "):
                uvs.append([float(x) for x in line.split()[1:3]])
            elif line.startswith("mtllib"):
                mtllib = line.strip()
            elif line.startswith("usemtl"):
                if current[1]:
                    groups.append(current)
                current = [line.split(maxsplit=1)[1].strip(), [], []]
            elif line.startswith("f "):
                vi, ti = [], []
                for tok in line.split()[1:]:
                    parts = tok.split("/")
                    vi.append(int(parts[0]) - 1)
                    ti.append(int(parts[1]) - 1 if len(parts) > 1 and parts[1] else -1)
                for k in range(1, len(vi) - 1):
                    current[1].append([vi[0], vi[k], vi[k + 1]])
                    current[2].append([ti[0], ti[k], ti[k + 1]])
    if current[1]:
        groups.append(current)
    V = np.asarray(verts, dtype=np.float64)
    T = np.asarray(uvs, dtype=np.float64) if uvs else None
    out = [(m, np.asarray(fv, dtype=np.int64), np.asarray(ft, dtype=np.int64) if T is not None else None) for m, fv, ft in groups]
    return V, T, mtllib, out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals `(V, 3)`: the area-weighted mean of the adjacent faces' normals, so that a
    simplified mesh is shaded smoothly rather than showing its facets."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], face_n)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 1e-12, n / np.maximum(length, 1e-12), np.array([0.0, 0.0, 1.0]))


def weld_vertices(vertices: np.ndarray, faces: np.ndarray, decimals: int = 6, min_share: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at the same position (coordinates rounded to `decimals`, 1 um for meshes in
    metres) when at least `min_share` of them repeat another's: `vertices (V', 3)` in the order of
    their first use, `faces (F', 3)` re-indexed, with faces that collapse to a line or a point
    dropped. Otherwise the mesh comes back as it was.

    Meshes exported triangle by triangle (many DAE and STL conversions) repeat each vertex for every
    face around it (about 80 % of the vertices are repeats); simplifying such a triangle soup
    removes whole faces instead of collapsing edges, which leaves holes in the rendered robot. A
    few repeats along a seam (texture or normal seams of a mesh made as one surface) do no such
    harm, and such meshes are left as they are."""
    _, first, inverse = np.unique(np.round(vertices, decimals), axis=0, return_index=True, return_inverse=True)
    if len(vertices) - len(first) < min_share * len(vertices):
        return vertices, faces
    order = np.argsort(first)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    new_faces = rank[inverse.reshape(-1)][faces]
    keep = (new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2]) & (new_faces[:, 0] != new_faces[:, 2])
    return vertices[first[order]], new_faces[keep]


def decimate_obj(src: str, dst: str, max_faces: int) -> int:
    """Write a simplified copy of OBJ `src` to `dst` (same folder layout for its .mtl); returns faces written."""
    import fast_simplification
    from scipy.spatial import cKDTree

    V, T, mtllib, groups = _parse_obj_groups(src)
    total = sum(len(fv) for _, fv, _ in groups)
    keep = min(1.0, max_faces / max(total, 1))
    lines = [mtllib + "\n"] if mtllib else []
    v_off, written = 0, 0
    body = []
    for mat, fv, ft in groups:
        used = np.unique(fv)
        remap = -np.ones(len(V), dtype=np.int64)
        remap[used] = np.arange(len(used))
        gv, gf = V[used], remap[fv]
        if keep < 1.0 and len(gf) > 50:
            target = max(12, int(len(gf) * keep))
            wv, wf = weld_vertices(gv, gf)
            nv, nf = fast_simplification.simplify(wv.astype(np.float32), wf.astype(np.int32), target_reduction=max(0.0, 1.0 - target / max(len(wf), 1)))
            nv, nf = np.asarray(nv, dtype=np.float64), np.asarray(nf, dtype=np.int64)
        else:
            nv, nf = gv, gf
        if len(nf) == 0:
            continue
        body.append("".join(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in nv))
        body.append("".join(f"vn {a:.4f} {b:.4f} {c:.4f}\n" for a, b, c in vertex_normals(nv, nf)))
        if T is not None and ft is not None:
            # UV of each new vertex: that of the nearest original vertex of this group
            uv_of_vertex = np.zeros((len(V), 2))
            valid = ft >= 0
            uv_of_vertex[fv[valid]] = T[ft[valid]]
            _, nearest = cKDTree(gv).query(nv)
            nuv = uv_of_vertex[used][nearest]
            body.append("".join(f"vt {a:.6f} {b:.6f}\n" for a, b in nuv))
        if mat:
            body.append(f"usemtl {mat}\n")
        if T is not None and ft is not None:
            body.append("".join(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}\n" for a, b, c in (nf + v_off + 1)))
        else:
            body.append("".join(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in (nf + v_off + 1)))
        v_off += len(nv)
        written += len(nf)
    tmp = dst + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(lines + body)
    os.replace(tmp, dst)
    return written


def decimated_urdf(urdf_path: str, cache_dir: str | None, max_faces: int) -> str:
    """Path of a URDF copy with OBJ meshes simplified to at most ~`max_faces` each (cached).

    `cache_dir=None` uses a folder under the system temp directory. Meshes in other formats are
    referenced unchanged. Material files and textures beside each OBJ are copied.
    """
    with open(urdf_path) as f:
        text = f.read()
    key = hashlib.sha1((os.path.abspath(urdf_path) + text + str(max_faces) + _FORMAT).encode()).hexdigest()[:16]
    root = os.path.join(cache_dir or os.path.join(tempfile.gettempdir(), "ctrnetx-mesh-cache"), key)
    out_urdf = os.path.join(root, os.path.basename(urdf_path))
    if os.path.exists(out_urdf):
        return out_urdf
    work = root + f".part{os.getpid()}"
    os.makedirs(work, exist_ok=True)
    base_dir = os.path.dirname(os.path.abspath(urdf_path))
    done: dict[str, str] = {}

    def replace(m: re.Match) -> str:
        src = resolve_mesh_path(m.group(1), base_dir)
        if not src.lower().endswith(".obj") or not os.path.exists(src):
            return f'filename="{os.path.abspath(src)}"'
        if src not in done:
            name = f"{len(done):03d}_{os.path.basename(src)}"
            decimate_obj(src, os.path.join(work, name), max_faces)
            for aux in os.listdir(os.path.dirname(src)):
                if aux.lower().endswith((".mtl", ".png", ".jpg", ".jpeg", ".tga", ".bmp")):
                    target = os.path.join(work, aux)
                    if not os.path.exists(target):
                        shutil.copy(os.path.join(os.path.dirname(src), aux), target)
            done[src] = os.path.join(root, name)
        return f'filename="{done[src]}"'

    new_text = re.sub(r'filename="([^"]+)"', replace, text)
    with open(os.path.join(work, os.path.basename(urdf_path)), "w") as f:
        f.write(new_text)
    try:
        os.rename(work, root)
    except OSError:  # another process finished first
        shutil.rmtree(work, ignore_errors=True)
    return out_urdf
