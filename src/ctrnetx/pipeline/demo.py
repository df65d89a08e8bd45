"""`ctrnetx demo`: make an episode with the synthetic engine (the whole robot in view by default,
the case the built-in model handles best; `view="partial"` for close cameras where parts leave the
frame), calibrate it with the built-in model and report the error against the ground truth."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ctrnetx.data.episode import load_episode
from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.errors import InputError
from ctrnetx.eval.episode_eval import episode_errors, load_ground_truth
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_episode
from ctrnetx.robot.spec import load_robot


VIEWS = ("full", "partial")


def run_demo(out: str, frames: int = 60, seed: int = 7, model_path: str | None = None, progress: bool = True, view: str = "full") -> dict:
    """Generate, calibrate, evaluate. Returns the errors and where things were written."""
    if view not in VIEWS:
        raise InputError(f"unknown view '{view}': use full or partial")
    data_dir = os.path.join(out, "synthetic")
    cfg = config_from_options("episode", 320, 240, frames)
    cfg = dataclasses.replace(cfg, p_episode_partial=1.0 if view == "partial" else 0.0)
    generate(SynthJob(data_dir, 1, seed, "panda", 1), cfg, progress=progress)
    episode_dir = os.path.join(data_dir, "episodes", "episode_00000")
    result = calibrate_episode(episode_dir, os.path.join(out, "calibration"), model_path, CalibrationConfig(mode="batch"), overlays=8, video=True, progress=progress)
    gt = load_ground_truth(episode_dir)
    robot = load_robot("panda")
    ep = load_episode(episode_dir, robot.joint_names)
    T = np.asarray(result["T_cam_base"])
    err = episode_errors(T, np.asarray(gt["T_cam_base"]), robot, ep.joints)
    visible_frames = sum(any(p["visible"] for p in fr["parts"].values()) for fr in gt["frames"])
    return {"episode": episode_dir, "calibration": os.path.join(out, "calibration", "calibration.json"), "errors": err, "result": result, "frames_with_robot": visible_frames, "frames": len(gt["frames"])}
