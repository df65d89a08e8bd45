"""The canonical episode format that `ctrnetx calibrate` reads::

    EPISODE/
      camera.json   {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "width": W, "height": H}  (optional "distortion")
      joints.csv    header "image,<joint names in robot order>"; one row per frame; radians
      images/       the frames named in joints.csv (png or jpg)
      robot.json    optional: {"robot": "panda"} or {"urdf": "path"} or {"spec": "path.yaml"}

Synthetic episodes also carry `ground_truth.json` (true `T_cam_base`, per-frame labels) and
`masks/` (per-frame robot masks, PNG, 255 = robot).
"""

from __future__ import annotations

import csv
import io
import json
import math
import glob
import os
from dataclasses import dataclass

import numpy as np

from ctrnetx.data.io import write_atomic_bytes, write_json
from ctrnetx.errors import InputError
from ctrnetx.geometry.intrinsics import Intrinsics


@dataclass
class Episode:
    """A loaded episode. `joints (T, J)` rad in the order of `joint_names`; image paths absolute."""

    root: str
    intrinsics: Intrinsics
    image_names: list[str]
    joints: np.ndarray
    joint_names: list[str]
    robot_ref: str
    distortion: np.ndarray | None = None

    def image_path(self, i: int) -> str:
        return os.path.join(self.root, "images", self.image_names[i])

    def __len__(self) -> int:
        return len(self.image_names)

    def mask_path(self, i: int) -> str:
        """`masks/<image stem>.png`: the robot's mask of frame `i` (non-zero = robot), when the episode has masks."""
        return os.path.join(self.root, "masks", os.path.splitext(self.image_names[i])[0] + ".png")


def robot_ref_of(root: str) -> str:
    """The robot an episode names in robot.json (default: panda)."""
    path = os.path.join(root, "robot.json")
    if not os.path.exists(path):
        return "panda"
    try:
        with open(path) as f:
            d = json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path} is not valid JSON ({e.msg}); write {{\"robot\": \"panda\"}} or {{\"urdf\": \"path\"}}") from None
    for key in ("robot", "spec", "urdf"):
        if key in d:
            ref = str(d[key])
            return ref if key == "robot" else resolved_robot_ref(ref, root)
    raise InputError(f"{path} needs a 'robot', 'spec' or 'urdf' entry")


def load_episode(root: str, expected_joint_names: list[str] | tuple[str, ...] | None = None) -> Episode:
    """Read and validate an episode folder. Raises `InputError` with the fix for any problem.

    With `expected_joint_names`, the joint columns must name exactly those joints (any order;
    the returned `joints` follow `expected_joint_names`).
    """
    if not os.path.isdir(root):
        raise InputError(f"episode folder not found: {root}")
    if not os.path.exists(os.path.join(root, "camera.json")) and not os.path.exists(os.path.join(root, "joints.csv")):
        inner = _episodes_below(root)
        if inner:
            raise InputError(f"{root} is not one episode but holds {len(inner)} (e.g. {inner[0]}); pass one of them, or use calibrate-all / evaluate on the folder")
    intr = Intrinsics.from_json_file(os.path.join(root, "camera.json"))
    with open(os.path.join(root, "camera.json")) as f:
        cam = json.load(f)
    distortion = None
    if cam.get("distortion") is not None:
        raw = cam["distortion"]
        if not isinstance(raw, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in raw):
            raise InputError(f"{os.path.join(root, 'camera.json')}: distortion must be a list of numbers (OpenCV order k1, k2, p1, p2[, k3, ...]), got {str(raw)[:60]}")
        if len(raw) not in (4, 5, 8, 12, 14):
            raise InputError(f"{os.path.join(root, 'camera.json')}: distortion has {len(raw)} coefficients; OpenCV takes 4, 5, 8, 12 or 14 (k1, k2, p1, p2[, k3, ...]), or leave it out")
        distortion = np.asarray(raw, dtype=np.float64)
        if not np.all(np.isfinite(distortion)):
            raise InputError(f"{os.path.join(root, 'camera.json')}: distortion contains NaN or infinity")
    jpath = os.path.join(root, "joints.csv")
    if not os.path.exists(jpath):
        raise InputError(f"joints file not found: {jpath}; write joints.csv with header image,<joint names>")
    with open(jpath, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or len(rows[0]) < 2 or rows[0][0].strip() != "image":
        raise InputError(f"{jpath}: the header must be 'image,<joint names in robot order>'")
    header = [h.strip() for h in rows[0][1:]]
    names, values = [], []
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header) + 1:
            raise InputError(f"{jpath} line {n}: expected {len(header) + 1} columns, got {len(row)}")
        try:
            vals = [float(c) for c in row[1:]]
        except ValueError:
            raise InputError(f"{jpath} line {n}: joint values must be numbers, got {row[1:]}") from None
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"{jpath} line {n}: joint values contain NaN or infinity")
        names.append(row[0].strip())
        values.append(vals)
    if not names:
        raise InputError(f"{jpath} has no frames")
    joints = np.asarray(values, dtype=np.float64)
    if expected_joint_names is not None:
        expected = list(expected_joint_names)
        if sorted(header) != sorted(expected):
            missing = [j for j in expected if j not in header]
            extra = [j for j in header if j not in expected]
            raise InputError(
                f"{jpath}: joint columns do not match the robot ({len(header)} given, {len(expected)} expected); "
                f"missing: {missing or 'none'}, unexpected: {extra or 'none'}"
            )
        joints = joints[:, [header.index(j) for j in expected]]
        header = expected
    missing = [n for n in names if not os.path.exists(os.path.join(root, "images", n))]
    if missing:
        raise InputError(f"{len(missing)} image(s) listed in joints.csv are missing from {os.path.join(root, 'images')}, e.g. {missing[0]}")
    return Episode(root, intr, names, joints, header, robot_ref_of(root), distortion)


def write_episode_files(root: str, intr: Intrinsics, image_names: list[str], joints: np.ndarray, joint_names, robot_ref: str) -> None:
    """Write camera.json, joints.csv and robot.json of an episode (images are written by the caller)."""
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    write_json(os.path.join(root, "camera.json"), intr.to_json())
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["image", *joint_names])
    for name, q in zip(image_names, np.asarray(joints)):
        w.writerow([name, *(f"{v:.8f}" for v in q)])
    write_atomic_bytes(os.path.join(root, "joints.csv"), buf.getvalue().encode())
    if not is_robot_file(robot_ref):
        write_json(os.path.join(root, "robot.json"), {"robot": robot_ref})
    else:
        key = "urdf" if robot_ref.endswith(".urdf") else "spec"
        write_json(os.path.join(root, "robot.json"), {key: stored_robot_path(robot_ref, root)})


def is_robot_file(ref: str) -> bool:
    """Whether a robot reference names a file (a spec .yaml or a .urdf) rather than a built-in robot."""
    return ref.endswith((".yaml", ".yml", ".urdf"))


def stored_robot_path(path: str, folder: str) -> str:
    """A robot spec or URDF path (absolute, or relative to the working directory) as a folder's
    metadata stores it: relative to `folder`, which is what readers resolve it against, so the
    folder still finds the file from another working directory, or when both move together."""
    return os.path.relpath(os.path.abspath(path), os.path.abspath(folder))


def resolved_robot_ref(ref: str, folder: str) -> str:
    """A robot reference read from `folder`'s metadata: a built-in name as it is; a file path
    relative to `folder` (as `stored_robot_path` writes it) or, for folders written before paths
    were stored that way, relative to the working directory."""
    if not is_robot_file(ref) or os.path.isabs(ref):
        return ref
    beside = os.path.join(folder, ref)
    return beside if os.path.exists(beside) or not os.path.exists(ref) else ref


def _episodes_below(folder: str) -> list[str]:
    """Folders at any depth under `folder` that hold a joints.csv, sorted."""
    return sorted(os.path.dirname(p) for p in glob.glob(os.path.join(folder, "**", "joints.csv"), recursive=True))


def find_episodes(data: str) -> list[str]:
    """Episode folders under `data` (the folder itself, `episodes/*`, or any child with joints.csv)."""
    if os.path.exists(os.path.join(data, "joints.csv")):
        return [data]
    found = _episodes_below(data)
    if not found:
        raise InputError(f"no episodes under {data}: an episode folder holds camera.json, joints.csv and images/")
    return found
