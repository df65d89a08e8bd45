"""Parse URDF text into plain data: links with visual meshes, joints with origins and axes.

File I/O stays at the edge: `parse_urdf(text, base_dir)` takes the XML text, so tests can
inline tiny robots. Mesh paths are resolved against `base_dir`; `package://NAME/rest` and
`package://rest` are resolved relative to the URDF's folder (the common layout of exported robots).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from ctrnetx.errors import InputError

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")


@dataclass
class VisualMesh:
    """One visual mesh of a link: file path, scale and `T_link_mesh` (4x4, m)."""

    filename: str
    T_link_mesh: np.ndarray
    scale: np.ndarray


@dataclass
class Link:
    name: str
    visuals: list[VisualMesh] = field(default_factory=list)


@dataclass
class Joint:
    """A URDF joint. `T_parent_joint` is the fixed origin (4x4); `axis` is a unit vector in the joint frame."""

    name: str
    type: str
    parent: str
    child: str
    T_parent_joint: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    mimic: str | None = None
    mimic_multiplier: float = 1.0
    mimic_offset: float = 0.0


@dataclass
class URDFModel:
    name: str
    links: dict[str, Link]
    joints: list[Joint]
    root: str
    source_path: str | None = None  # the file it was read from, when there is one


def _floats(text: str | None, n: int, default: float, what: str) -> np.ndarray:
    if text is None:
        return np.full(n, default, dtype=np.float64)
    try:
        vals = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError:
        raise InputError(f"URDF: cannot read numbers in {what}='{text}'") from None
    if vals.shape != (n,):
        raise InputError(f"URDF: {what}='{text}' should have {n} numbers")
    return vals


def origin_to_matrix(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """URDF origin (xyz in m, rpy in rad, R = Rz(y) Ry(p) Rx(r)) -> 4x4 float64."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = xyz
    return T


def _origin(elem: ET.Element | None, what: str) -> np.ndarray:
    if elem is None:
        return np.eye(4)
    return origin_to_matrix(_floats(elem.get("xyz"), 3, 0.0, f"{what} xyz"), _floats(elem.get("rpy"), 3, 0.0, f"{what} rpy"))


def resolve_mesh_path(filename: str, base_dir: str) -> str:
    """Turn a URDF mesh reference into a file path (see the module docstring for the rules)."""
    if filename.startswith("package://"):
        rest = filename[len("package://") :]
        candidate = os.path.join(base_dir, rest)
        if os.path.exists(candidate):
            return candidate
        # package://<package_name>/path: drop the package name
        parts = rest.split("/", 1)
        if len(parts) == 2:
            return os.path.join(base_dir, parts[1])
        return candidate
    if filename.startswith("file://"):
        filename = filename[len("file://") :]
    return filename if os.path.isabs(filename) else os.path.join(base_dir, filename)


def parse_urdf(text: str, base_dir: str = ".") -> URDFModel:
    """Parse URDF XML text. Raises `InputError` for malformed XML, unknown joint types or a non-tree."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise InputError(f"URDF is not valid XML: {e}") from None
    if root.tag != "robot":
        raise InputError(f"URDF root element must be <robot>, got <{root.tag}>")
    links: dict[str, Link] = {}
    for le in root.findall("link"):
        name = le.get("name")
        if not name:
            raise InputError("URDF: a <link> has no name")
        link = Link(name)
        for ve in le.findall("visual"):
            me = ve.find("geometry/mesh")
            if me is None or not me.get("filename"):
                continue  # primitive shapes are not used for rendering keypoints; skipped
            link.visuals.append(
                VisualMesh(
                    resolve_mesh_path(me.get("filename"), base_dir),
                    _origin(ve.find("origin"), f"link {name} visual origin"),
                    _floats(me.get("scale"), 3, 1.0, f"link {name} mesh scale"),
                )
            )
        links[name] = link
    if not links:
        raise InputError("URDF has no <link> elements")
    joints: list[Joint] = []
    for je in root.findall("joint"):
        name = je.get("name") or "?"
        jtype = je.get("type")
        if jtype not in JOINT_TYPES:
            raise InputError(f"URDF joint '{name}' has unsupported type '{jtype}' (supported: {', '.join(JOINT_TYPES)})")
        pe, ce = je.find("parent"), je.find("child")
        if pe is None or ce is None:
            raise InputError(f"URDF joint '{name}' needs <parent link=...> and <child link=...>")
        parent, child = pe.get("link"), ce.get("link")
        for ln in (parent, child):
            if ln not in links:
                raise InputError(f"URDF joint '{name}' refers to unknown link '{ln}'")
        axis = _floats(je.find("axis").get("xyz") if je.find("axis") is not None else None, 3, 0.0, f"joint {name} axis")
        if je.find("axis") is None:
            axis = np.array([1.0, 0.0, 0.0])
        if jtype != "fixed":
            n = np.linalg.norm(axis)
            if n < 1e-9:
                raise InputError(f"URDF joint '{name}' has a zero axis")
            axis = axis / n
        lim = je.find("limit")
        lower = _floats(lim.get("lower"), 1, -np.inf, f"joint {name} limit lower")[0] if lim is not None else -np.inf
        upper = _floats(lim.get("upper"), 1, np.inf, f"joint {name} limit upper")[0] if lim is not None else np.inf
        if jtype == "continuous":
            lower, upper = -np.inf, np.inf
        mim = je.find("mimic")
        joints.append(
            Joint(
                name,
                jtype,
                parent,
                child,
                _origin(je.find("origin"), f"joint {name} origin"),
                axis,
                lower,
                upper,
                mimic=mim.get("joint") if mim is not None else None,
                mimic_multiplier=_floats(mim.get("multiplier"), 1, 1.0, f"joint {name} mimic multiplier")[0] if mim is not None else 1.0,
                mimic_offset=_floats(mim.get("offset"), 1, 0.0, f"joint {name} mimic offset")[0] if mim is not None else 0.0,
            )
        )
    names = {j.name for j in joints}
    for j in joints:
        if j.mimic is not None and j.mimic not in names:
            raise InputError(f"URDF joint '{j.name}' mimics joint '{j.mimic}', which the URDF does not have; fix the <mimic joint=...> name")
    children = [j.child for j in joints]
    if len(set(children)) != len(children):
        raise InputError("URDF is not a tree: a link has two parent joints")
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise InputError(f"URDF must have exactly one root link, found {len(roots)}: {roots[:5]}")
    return URDFModel(root.get("name", "robot"), links, joints, roots[0])
