"""Compare a calibration with an episode's ground truth (`ground_truth.json` of synthetic episodes)."""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from ctrnetx.errors import InputError
from ctrnetx.eval.metrics import add_error, pose_errors
from ctrnetx.robot.model import Robot


def load_ground_truth(episode_dir: str) -> dict:
    path = os.path.join(episode_dir, "ground_truth.json")
    if not os.path.exists(path):
        raise InputError(f"no ground truth in {episode_dir} (ground_truth.json); evaluation needs it")
    with open(path) as f:
        return json.load(f)


def episode_errors(T_est: np.ndarray | None, T_true: np.ndarray, robot: Robot, joints: np.ndarray, keypoint_set: str = "dream") -> dict:
    """ADD (m) averaged over the episode's frames (the keypoints move with the joints), and the
    rotation / translation error of `T_cam_base`."""
    pts = robot.keypoints(torch.as_tensor(joints, dtype=torch.float64), keypoint_set).numpy()
    adds = [add_error(T_est, T_true, p) for p in pts]
    return {"add_m": float(np.mean(adds)), **pose_errors(T_est, T_true)}
