"""Calibration logic on synthetic episodes with oracle detections (ground-truth projections plus
noise and outliers), so the geometry is tested apart from the network."""

import os

import numpy as np
import pytest
import torch

from ctrnetx.data.episode import load_episode
from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.eval.episode_eval import episode_errors, load_ground_truth
from ctrnetx.pipeline.calibrate import (
    CalibrationConfig,
    calibrate_from_detections,
    combine_poses,
)
from ctrnetx.pipeline.detect import Detections


@pytest.fixture(scope="module")
def episode_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ep"))
    cfg = config_from_options("episode", 320, 240, 12)
    generate(SynthJob(out, 1, seed=11, workers=1), cfg, progress=False)
    return os.path.join(out, "episodes", "episode_00000")


def _oracle(ep, gt, panda, noise_px, outlier_frac, seed=0):
    rng = np.random.default_rng(seed)
    T = np.asarray(gt["T_cam_base"])
    pts = panda.keypoints(torch.as_tensor(ep.joints), "ctrnetx").numpy()
    c = pts @ T[:3, :3].T + T[:3, 3]
    uv = np.stack([ep.intrinsics.fx * c[..., 0] / c[..., 2] + ep.intrinsics.cx, ep.intrinsics.fy * c[..., 1] / c[..., 2] + ep.intrinsics.cy], -1)
    inside = np.array([fr["keypoints"]["ctrnetx"]["in_frame"] for fr in gt["frames"]])
    uv = uv + rng.normal(0, noise_px, uv.shape)
    out = rng.random(inside.shape) < outlier_frac
    uv[out] += rng.uniform(-60, 60, (int(out.sum()), 2))
    conf = np.where(inside, 0.9, 0.02)
    parts = np.array([[fr["parts"][p]["visible"] for p in panda.part_names] for fr in gt["frames"]], dtype=float)
    return Detections(uv, conf, parts, np.zeros((len(ep), 1, 1))), T


@pytest.mark.parametrize("mode", ["batch", "single"])
def test_oracle_detections_recover_the_pose(episode_dir, panda, mode):
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.5, 0.1)
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(mode=mode, bootstrap=10))
    assert cal.T_cam_base is not None
    err = episode_errors(cal.T_cam_base, T_true, panda, ep.joints)
    assert err["add_m"] < 0.01 and err["rotation_deg"] < 1.0
    assert len(cal.frames) == len(ep)
    if mode == "batch":
        assert cal.summary["uncertainty"]["std_translation_m"] < 0.02
        assert "bootstrap_std_translation_m" in cal.summary["uncertainty"]
    else:
        assert all(("T_cam_base" in f) for f in cal.frames)


def test_no_usable_keypoints_gives_a_reason(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, _ = _oracle(ep, gt, panda, 0.5, 0.0)
    det.confidence[:] = 0.0
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig())
    assert cal.T_cam_base is None and "at least 4" in cal.summary["reason"]
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(mode="single"))
    assert cal.T_cam_base is None and all(f["T_cam_base"] is None and f["reason"] for f in cal.frames)


def test_combine_poses_ignores_an_outlier_frame():
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 1.0]
    bad = T.copy()
    bad[:3, 3] += [0.5, 0, 0]
    Ts = [T.copy() for _ in range(5)] + [bad]
    assert np.allclose(combine_poses(Ts), T)
