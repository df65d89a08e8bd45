"""Extrinsics in the conventions datasets store them, and `dataset_extrinsics.json`.

ctrnetx speaks of `T_cam_base`: the robot base pose in the camera frame (4x4, metres; OpenCV
camera axes: x right, y down, z forward), so that `p_cam = T_cam_base @ p_base`.

DROID (`trajectory.h5`, `observation/camera_extrinsics/<serial>_left`, one row per step) stores
the opposite direction as six numbers: the camera pose in the robot base frame, `[x, y, z, rx, ry,
rz]`, translation in metres and extrinsic x-y-z Euler angles in radians (scipy's
`Rotation.from_euler("xyz", ...)`), with OpenCV camera axes. `T_base_cam` built from them is the
inverse of `T_cam_base`.

An episode may carry the pose its dataset claims in `EPISODE/dataset_extrinsics.json`:
`{"T_cam_base": 4x4, "source": "..."}` (written by `ctrnetx convert`), kept apart from
`ground_truth.json` (a reference that scores, which a dataset's own extrinsics need not be).
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ctrnetx.data.io import write_json
from ctrnetx.errors import InputError
from ctrnetx.geometry.se3 import inverse

DATASET_EXTRINSICS = "dataset_extrinsics.json"


def droid_to_T_cam_base(vector) -> np.ndarray:
    """`T_cam_base (4, 4)` from a DROID camera extrinsic `[x, y, z, rx, ry, rz]`."""
    v = np.asarray(vector, dtype=np.float64).reshape(-1)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise InputError(f"a DROID camera extrinsic is 6 finite numbers [x, y, z, rx, ry, rz], got {np.asarray(vector).tolist()}")
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = Rotation.from_euler("xyz", v[3:]).as_matrix()
    T_base_cam[:3, 3] = v[:3]
    return invert(T_base_cam)


def T_cam_base_to_droid(T_cam_base: np.ndarray) -> list[float]:
    """The DROID camera extrinsic `[x, y, z, rx, ry, rz]` of `T_cam_base (4, 4)`."""
    T_base_cam = invert(check_pose(T_cam_base, "T_cam_base"))
    euler = Rotation.from_matrix(T_base_cam[:3, :3]).as_euler("xyz")
    return [float(x) for x in (*T_base_cam[:3, 3], *euler)]


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform `(4, 4)` as a numpy array (`geometry.se3.inverse`)."""
    return inverse(torch.as_tensor(np.asarray(T, dtype=np.float64))).numpy()


def check_pose(T, what: str) -> np.ndarray:
    """`T` as a (4, 4) float array; `InputError` naming `what` unless it is a finite rigid transform."""
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(f"{what} is not a rigid transform (its rotation part is not a rotation, or its last row is not 0 0 0 1)")
    return T


def write_dataset_extrinsics(episode_dir: str, T_cam_base: np.ndarray, source: str, **extra) -> str:
    """Write `episode_dir/dataset_extrinsics.json`; returns its path."""
    path = os.path.join(episode_dir, DATASET_EXTRINSICS)
    write_json(path, {"T_cam_base": check_pose(T_cam_base, "T_cam_base").tolist(), "source": source, **extra})
    return path


def read_dataset_extrinsics(episode_dir: str) -> dict | None:
    """The episode's `dataset_extrinsics.json` (`T_cam_base` as a (4, 4) array), or None if it has none."""
    path = os.path.join(episode_dir, DATASET_EXTRINSICS)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"cannot read {path}: {e}") from None
    if not isinstance(d, dict) or "T_cam_base" not in d:
        raise InputError(f"{path} needs a 4x4 T_cam_base")
    d["T_cam_base"] = check_pose(d["T_cam_base"], f"T_cam_base in {path}")
    return d
