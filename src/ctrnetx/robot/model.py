"""`Robot`: a URDF compiled once into tensors for batched, differentiable forward kinematics,
plus keypoint sets and part groups read from data.

A robot is data: `Robot` is built from a URDF and a small spec (see `ctrnetx.robot.spec`);
there is no class per robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ctrnetx.errors import InputError
from ctrnetx.geometry.se3 import inverse, skew
from ctrnetx.robot.urdf import URDFModel, VisualMesh


@dataclass(frozen=True)
class KeypointSet:
    """Keypoints fixed to links: `offsets (K, 3)` in each link's frame (m), names and part labels."""

    name: str
    names: tuple[str, ...]
    links: tuple[str, ...]
    offsets: np.ndarray
    parts: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.names)


def _motion_generators(axes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per joint `(N, 4, 4)`: `K` (cross-product matrix of the unit axis), `K @ K`, and `P` (the axis
    as a translation), so that a joint moved by angle `a` or shift `d` is `I + sin(a) K +
    (1 - cos(a)) K K + d P`."""
    n = len(axes)
    unit = axes / axes.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    K = torch.zeros(n, 4, 4, dtype=axes.dtype)
    K[:, :3, :3] = skew(unit)
    P = torch.zeros(n, 4, 4, dtype=axes.dtype)
    P[:, :3, 3] = unit
    return K, K @ K, P


@dataclass
class Robot:
    """A kinematic tree with named actuated joints, meshes, keypoint sets and part groups.

    Build it with `ctrnetx.robot.load_robot`; fields are plain data. Keypoint sets are
    built lazily from `keypoint_set_builders` (name -> function returning a `KeypointSet`).
    """

    name: str
    urdf: URDFModel
    base_link: str
    joint_names: tuple[str, ...]
    default_joint_values: dict[str, float]
    parts: dict[str, tuple[str, ...]]
    keypoint_set_builders: dict[str, Callable[[], KeypointSet]]
    tool_links: tuple[str, ...] = ()  # links of the mounted tool (gripper); synthetic data may swap them
    flange_link: str | None = None  # where a tool is mounted
    home_joint_values: tuple[float, ...] | None = None  # a typical working pose (rad), for sampling
    link_names: tuple[str, ...] = field(init=False)
    _joint_order: list = field(init=False, repr=False)
    _mesh_geometry: dict = field(init=False, repr=False, default_factory=dict)  # cached centroids and keypoint normals

    def __post_init__(self) -> None:
        children: dict[str, list] = {}
        for j in self.urdf.joints:
            children.setdefault(j.parent, []).append(j)
        order, links = [], [self.urdf.root]
        stack = [self.urdf.root]
        while stack:  # breadth-first: a parent joint always comes before its children
            ln = stack.pop(0)
            for j in children.get(ln, []):
                order.append(j)
                links.append(j.child)
                stack.append(j.child)
        self.link_names = tuple(links)
        self._joint_order = order
        known = {j.name: j for j in self.urdf.joints}
        for jn in self.joint_names:
            if jn not in known:
                raise InputError(f"robot '{self.name}': joint '{jn}' is not in the URDF (joints: {', '.join(known)})")
            if known[jn].type == "fixed":
                raise InputError(f"robot '{self.name}': joint '{jn}' is fixed and cannot be actuated")
        if self.base_link not in self.link_names:
            raise InputError(f"robot '{self.name}': base link '{self.base_link}' is not in the URDF")
        if self.home_joint_values is not None and len(self.home_joint_values) != len(self.joint_names):
            raise InputError(f"robot '{self.name}': home_joint_values needs {len(self.joint_names)} values")
        for ln in (*self.tool_links, *([self.flange_link] if self.flange_link else [])):
            if ln not in self.link_names:
                raise InputError(f"robot '{self.name}': tool/flange link '{ln}' is not in the URDF")
        for part, plinks in self.parts.items():
            for ln in plinks:
                if ln not in self.link_names:
                    raise InputError(f"robot '{self.name}': part '{part}' names unknown link '{ln}'")
        self._link_index = {n: i for i, n in enumerate(self.link_names)}
        self._parent_index = [-1] + [self._link_index[j.parent] for j in order]
        self._origins = torch.tensor(np.stack([j.T_parent_joint for j in order]) if order else np.zeros((0, 4, 4)))
        self._axes = torch.tensor(np.stack([j.axis for j in order]) if order else np.zeros((0, 3)))
        self._q_index = {n: i for i, n in enumerate(self.joint_names)}
        self._joints_by_name = known
        sources = [self._value_source(j) for j in order]
        self._value_map = torch.tensor(np.stack([c for c, *_ in sources], 1) if order else np.zeros((self.num_joints, 0)))
        self._value_consts = [(free, mult, off) for _, free, mult, off in sources]
        self._is_revolute = torch.tensor([float(j.type in ("revolute", "continuous")) for j in order], dtype=torch.float64)
        self._is_prismatic = torch.tensor([float(j.type == "prismatic") for j in order], dtype=torch.float64)
        self._motion_generators = _motion_generators(self._axes)
        self._built_sets: dict[str, KeypointSet] = {}

    # ------------------------------------------------------------------ joints
    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def joint_limits(self) -> np.ndarray:
        """`(J, 2)` lower and upper limits of the actuated joints (rad or m)."""
        by_name = {j.name: j for j in self.urdf.joints}
        return np.array([[by_name[n].lower, by_name[n].upper] for n in self.joint_names], dtype=np.float64)

    def default_home(self) -> np.ndarray:
        """`home_joint_values`, else the middle of each joint's range (0 for unbounded joints)."""
        if self.home_joint_values is not None:
            return np.asarray(self.home_joint_values, dtype=np.float64)
        lim = self.joint_limits
        mid = 0.5 * (lim[:, 0] + lim[:, 1])
        return np.where(np.isfinite(mid), mid, 0.0)

    def link_index(self, link: str) -> int:
        if link not in self._link_index:
            raise InputError(f"robot '{self.name}' has no link '{link}'")
        return self._link_index[link]

    def check_joints(self, q) -> torch.Tensor:
        """Validate joint values `(B, J)` or `(J,)`; return a `(B, J)` tensor. Raises `InputError`."""
        q = torch.as_tensor(q)
        if not q.is_floating_point():
            q = q.to(torch.float64)
        if q.dim() == 1:
            q = q.unsqueeze(0)
        if q.dim() != 2 or q.shape[1] != self.num_joints:
            raise InputError(
                f"robot '{self.name}' has {self.num_joints} joints ({', '.join(self.joint_names)}), "
                f"got joint values of shape {tuple(q.shape)}"
            )
        if not torch.isfinite(q).all():
            rows = torch.nonzero(~torch.isfinite(q).all(1)).flatten().tolist()
            raise InputError(f"joint values contain NaN or infinity (rows {rows[:5]}); fix the joint readings")
        return q

    def _value_source(self, joint) -> tuple[np.ndarray, str | None, float, float]:
        """How a joint's value is made: `coeffs (J,)` on the actuated joints, or the name of a
        non-actuated source joint, times a multiplier plus an offset (mimic chains unrolled)."""
        coeffs = np.zeros(self.num_joints)
        if joint.name in self._q_index:
            coeffs[self._q_index[joint.name]] = 1.0
            return coeffs, None, 1.0, 0.0
        if joint.mimic is not None:
            src = self._joints_by_name[joint.mimic]
            c, free, mult, off = self._value_source(src)
            m = joint.mimic_multiplier
            return m * c, free, m * mult, m * off + joint.mimic_offset
        return coeffs, joint.name, 1.0, 0.0

    def _joint_values(self, q: torch.Tensor, extra: dict[str, float]) -> torch.Tensor:
        """Values `(B, N)` of every joint in tree order: actuated from `q (B, J)`, mimic joints from
        their source, others from `extra`, else the spec's default, else 0."""
        const = [
            off + (mult * float(extra.get(free, self.default_joint_values.get(free, 0.0))) if free is not None else 0.0)
            for free, mult, off in self._value_consts
        ]
        values = q @ self._value_map.to(dtype=q.dtype, device=q.device)
        return values + torch.tensor(const, dtype=q.dtype, device=q.device)

    # ------------------------------------------------------------------ kinematics
    def forward_kinematics(self, q, extra_joints: dict[str, float] | None = None) -> torch.Tensor:
        """Batched FK: joint values `(B, J)` (rad / m) -> `T_base_link` `(B, L, 4, 4)` in `link_names` order.

        Joints that are not actuated take `extra_joints[name]`, else the spec's default, else 0
        (mimic joints follow their source). Differentiable with respect to `q`.
        """
        q = self.check_joints(q)
        B, dtype, device = q.shape[0], q.dtype, q.device
        eye = torch.eye(4, dtype=dtype, device=device).expand(B, 4, 4)
        if not self._joint_order:
            return eye.unsqueeze(1)
        values = self._joint_values(q, extra_joints or {})  # (B, N)
        angle = (values * self._is_revolute.to(dtype=dtype, device=device)).unsqueeze(-1).unsqueeze(-1)
        shift = (values * self._is_prismatic.to(dtype=dtype, device=device)).unsqueeze(-1).unsqueeze(-1)
        # all joint motions at once: Rodrigues about the unit axis (revolute), a shift along it (prismatic)
        K, K2, P = (g.to(dtype=dtype, device=device) for g in self._motion_generators)
        motion = torch.eye(4, dtype=dtype, device=device) + torch.sin(angle) * K + (1 - torch.cos(angle)) * K2 + shift * P
        T_parent_child = self._origins.to(dtype=dtype, device=device) @ motion  # (B, N, 4, 4)
        T = [eye]
        for i in range(len(self._joint_order)):
            T.append(T[self._parent_index[i + 1]] @ T_parent_child[:, i])
        T_root_link = torch.stack(T, 1)
        base = self._link_index[self.base_link]
        if base == 0:
            return T_root_link
        return inverse(T_root_link[:, base : base + 1]) @ T_root_link

    # ------------------------------------------------------------------ keypoints
    @property
    def keypoint_set_names(self) -> tuple[str, ...]:
        return tuple(self.keypoint_set_builders)

    def keypoint_set(self, set_name: str) -> KeypointSet:
        """The named keypoint set, built on first use (mesh sampling is not free) and cached."""
        if set_name not in self.keypoint_set_builders:
            raise InputError(f"robot '{self.name}' has no keypoint set '{set_name}' (available: {', '.join(self.keypoint_set_builders)})")
        if set_name not in self._built_sets:
            self._built_sets[set_name] = self.keypoint_set_builders[set_name]()
        return self._built_sets[set_name]

    def keypoints(self, q, set_name: str, extra_joints: dict[str, float] | None = None, T_base_link: torch.Tensor | None = None, shrink: float = 1.0) -> torch.Tensor:
        """3D keypoints in the base frame, `(B, K, 3)` (m), for joint values `(B, J)`.

        Pass a precomputed `T_base_link` `(B, L, 4, 4)` to skip FK. `shrink < 1` moves each
        keypoint towards its link's mesh centroid `c` (link frame: `c + shrink * (p - c)`): where a
        detector that pulls surface keypoints inside the link's outline places them.
        """
        kps = self.keypoint_set(set_name)
        if T_base_link is None:
            T_base_link = self.forward_kinematics(q, extra_joints)
        idx = torch.tensor([self._link_index[ln] for ln in kps.links], device=T_base_link.device)
        T = T_base_link[:, idx]  # (B, K, 4, 4)
        offsets = kps.offsets
        if shrink != 1.0:
            centre = np.stack([self._centroid(ln, off) for ln, off in zip(kps.links, kps.offsets)])
            offsets = centre + shrink * (kps.offsets - centre)
        off = torch.as_tensor(offsets, dtype=T.dtype, device=T.device)
        return (T[..., :3, :3] @ off.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]

    def _centroid(self, link: str, fallback: np.ndarray) -> np.ndarray:
        c = self.link_centroid(link)
        return fallback if c is None else c

    def keypoint_normals(self, set_name: str) -> np.ndarray:
        """Outward surface normals `(K, 3)` of a keypoint set in each keypoint's link frame; NaN
        rows for keypoints that are not on their link's mesh surface (e.g. link origins)."""
        key = ("normals", set_name)
        if key not in self._mesh_geometry:
            from ctrnetx.robot.mesh import link_mesh, surface_normals_at

            kps = self.keypoint_set(set_name)
            normals = np.full((len(kps), 3), np.nan)
            for link in dict.fromkeys(kps.links):
                mesh = link_mesh(self.meshes(link))
                if mesh is not None:
                    rows = [i for i, ln in enumerate(kps.links) if ln == link]
                    normals[rows] = surface_normals_at(*mesh, kps.offsets[rows])
            self._mesh_geometry[key] = normals
        return self._mesh_geometry[key]

    def link_centroid(self, link: str) -> np.ndarray | None:
        """Area-weighted centroid `(3,)` m of a link's visual meshes in the link frame; None for a
        link without meshes."""
        key = ("centroid", link)
        if key not in self._mesh_geometry:
            from ctrnetx.robot.mesh import link_mesh, surface_centroid

            mesh = link_mesh(self.meshes(link))
            self._mesh_geometry[key] = surface_centroid(*mesh) if mesh is not None else None
        return self._mesh_geometry[key]

    def meshes(self, link: str) -> list[VisualMesh]:
        """Visual meshes of a link (file, `T_link_mesh`, scale), for rendering."""
        return self.urdf.links[link].visuals

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(self.parts)

    @property
    def tool_part(self) -> str | None:
        """The part the tool is mounted on (it holds the flange link, else a tool link); None when
        the spec names neither or no part holds them."""
        for link in ([self.flange_link] if self.flange_link else []) + list(self.tool_links):
            for part, links in self.parts.items():
                if link in links:
                    return part
        return None
