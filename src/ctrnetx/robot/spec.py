"""Load a `Robot` from a built-in name, a robot spec YAML, or a bare URDF.

Robot spec YAML (all keys but `urdf` optional)::

    name: panda
    urdf: pybullet_data://franka_panda/panda.urdf   # or a path relative to this YAML file
    base_link: panda_link0                          # default: the URDF root
    joints: [panda_joint1, ..., panda_joint7]       # actuated joints in order; default: all movable, non-mimic
    default_joint_values: {panda_finger_joint1: 0.04}
    tool_links: [panda_hand]                        # the mounted gripper; synthetic data may swap it
    flange_link: panda_link8                        # where a tool is mounted; its part is `Robot.tool_part`
    home_joint_values: [0, -0.785, 0, -2.356, 0, 1.571, 0.785]  # a typical working pose, for sampling
    parts:                                          # part name -> links; default: every link its own part
      base: [panda_link0]
      end_effector: [panda_link6, panda_link7, panda_hand]
    keypoint_sets:
      mine:                                         # explicit points, offsets in the link frame (m)
        points:
          - {name: base_front, link: panda_link0, xyz: [0.05, 0.0, 0.02]}   # optional `part:`
      surface:                                      # or N well-spread points sampled on each link's mesh
        sample: {per_link: 4, links: [panda_link0, panda_link6], seed: 0}
      more:                                         # the points of other sets first, then its own
        include: [mine]
        points: [...]

Every robot also gets the set `links` (one keypoint at each link origin) and, when any link has
meshes, `surface` (4 points per mesh-carrying link), unless the spec defines sets of those names.
A keypoint's part is its explicit `part`, else the part group that holds its link, else the link name.
"""

from __future__ import annotations

import os
from functools import partial
from importlib import resources

import numpy as np
import yaml

from ctrnetx.errors import InputError
from ctrnetx.robot.mesh import link_mesh, sample_surface
from ctrnetx.robot.model import KeypointSet, Robot
from ctrnetx.robot.urdf import parse_urdf

PYBULLET_DATA_PREFIX = "pybullet_data://"


def builtin_robots() -> list[str]:
    """Names of the robot specs shipped with ctrnetx."""
    folder = resources.files("ctrnetx.robot") / "robots"
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def _resolve_urdf_path(ref: str, spec_dir: str) -> str:
    if ref.startswith(PYBULLET_DATA_PREFIX):
        import pybullet_data

        return os.path.join(pybullet_data.getDataPath(), ref[len(PYBULLET_DATA_PREFIX) :])
    return ref if os.path.isabs(ref) else os.path.join(spec_dir, ref)


def _read_urdf(path: str):
    if not os.path.exists(path):
        raise InputError(f"URDF file not found: {path}")
    try:
        with open(path) as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read URDF {path}: {e}") from None
    model = parse_urdf(text, os.path.dirname(os.path.abspath(path)))
    model.source_path = os.path.abspath(path)
    return model


def _part_for(link: str, parts: dict[str, tuple[str, ...]]) -> str:
    for part, links in parts.items():
        if link in links:
            return part
    return link


def _mesh_points(robot_urdf, link: str, n: int, seed: int) -> np.ndarray:
    mesh = link_mesh(robot_urdf.links[link].visuals)
    if mesh is None:
        raise InputError(f"cannot sample keypoints on link '{link}': it has no visual mesh")
    return sample_surface(*mesh, n, seed=seed)


def _build_set(name: str, entry: dict, urdf, parts, link_names, all_sets: dict) -> KeypointSet:
    names, links, offsets, labels = [], [], [], []
    for other in entry.get("include") or ():
        inc = _build_set(other, all_sets[other], urdf, parts, link_names, all_sets)
        names.extend(inc.names)
        links.extend(inc.links)
        offsets.extend(inc.offsets.tolist())
        labels.extend(inc.parts)
    if "points" in entry:
        for i, p in enumerate(entry["points"]):
            link = p.get("link")
            if link not in link_names:
                raise InputError(f"keypoint set '{name}', point {i}: unknown link '{link}'")
            xyz = p.get("xyz", [0.0, 0.0, 0.0])
            if len(xyz) != 3:
                raise InputError(f"keypoint set '{name}', point {i}: xyz needs 3 numbers")
            names.append(str(p.get("name", f"{link}_{i}")))
            links.append(link)
            offsets.append([float(x) for x in xyz])
            labels.append(str(p.get("part", _part_for(link, parts))))
    if "sample" in entry:
        s = entry["sample"] or {}
        per_link = int(s.get("per_link", 4))
        sample_links = s.get("links") or [ln for ln in link_names if urdf.links[ln].visuals]
        for link in sample_links:
            if link not in link_names:
                raise InputError(f"keypoint set '{name}': unknown link '{link}'")
            pts = _mesh_points(urdf, link, per_link, int(s.get("seed", 0)))
            for k, xyz in enumerate(pts):
                names.append(f"{link}_s{k}")
                links.append(link)
                offsets.append(xyz.tolist())
                labels.append(_part_for(link, parts))
    if not names:
        raise InputError(f"keypoint set '{name}' is empty")
    return KeypointSet(name, tuple(names), tuple(links), np.asarray(offsets, dtype=np.float64), tuple(labels))


def robot_from_spec(spec: dict, spec_dir: str = ".") -> Robot:
    """Build a `Robot` from a parsed spec dict (see the module docstring)."""
    if "urdf" not in spec:
        raise InputError("robot spec needs a 'urdf' entry")
    urdf = _read_urdf(_resolve_urdf_path(str(spec["urdf"]), spec_dir))
    return robot_from_urdf_model(urdf, spec)


def robot_from_urdf_model(urdf, spec: dict | None = None) -> Robot:
    spec = spec or {}
    link_names = list(urdf.links)
    movable = [j.name for j in urdf.joints if j.type != "fixed" and j.mimic is None]
    joint_names = tuple(spec.get("joints") or movable)
    parts = {str(k): tuple(v) for k, v in (spec.get("parts") or {ln: [ln] for ln in link_names}).items()}
    sets_spec = dict(spec.get("keypoint_sets") or {})
    sets_spec.setdefault("links", {"points": [{"name": ln, "link": ln} for ln in link_names]})
    if any(urdf.links[ln].visuals for ln in link_names):
        sets_spec.setdefault("surface", {"sample": {"per_link": 4}})
    for name, entry in sets_spec.items():
        if not isinstance(entry, dict) or not ({"points", "sample", "include"} & set(entry)):
            raise InputError(f"keypoint set '{name}' needs 'points', 'sample' or 'include'")
        for other in entry.get("include") or ():
            if other not in sets_spec or other == name or (sets_spec[other] or {}).get("include"):
                raise InputError(f"keypoint set '{name}' includes '{other}', which is not another set without includes")
    sets = {name: partial(_build_set, name, entry, urdf, parts, link_names, sets_spec) for name, entry in sets_spec.items()}
    return Robot(
        name=str(spec.get("name", urdf.name)),
        urdf=urdf,
        base_link=str(spec.get("base_link", urdf.root)),
        joint_names=joint_names,
        default_joint_values={str(k): float(v) for k, v in (spec.get("default_joint_values") or {}).items()},
        parts=parts,
        keypoint_set_builders=sets,
        tool_links=tuple(spec.get("tool_links") or ()),
        flange_link=spec.get("flange_link"),
        home_joint_values=tuple(float(x) for x in spec["home_joint_values"]) if spec.get("home_joint_values") else None,
    )


def load_robot(name_or_path: str) -> Robot:
    """A built-in robot by name (`panda`), a robot spec `.yaml`, or a bare `.urdf` file.

    Raises `InputError` for an unknown name, a missing or malformed file.
    """
    ref = str(name_or_path)
    if ref.endswith((".yaml", ".yml")):
        path = ref
    elif ref.endswith(".urdf"):
        return robot_from_urdf_model(_read_urdf(ref))
    else:
        if ref not in builtin_robots():
            raise InputError(f"unknown robot '{ref}': use one of {', '.join(builtin_robots())}, a robot spec .yaml or a .urdf file")
        path = str(resources.files("ctrnetx.robot") / "robots" / f"{ref}.yaml")
    if not os.path.exists(path):
        raise InputError(f"robot spec not found: {path}")
    try:
        with open(path) as f:
            spec = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise InputError(f"robot spec {path} is not valid YAML: {e}") from None
    if not isinstance(spec, dict):
        raise InputError(f"robot spec {path} must be a mapping")
    return robot_from_spec(spec, os.path.dirname(os.path.abspath(path)))
