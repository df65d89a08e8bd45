"""Self-training: gradients reach the keypoint heatmaps through PnP and the silhouette, the loop
writes a model and resumes, and a run refuses other settings in its folder."""

import json
import os

import numpy as np
import pytest
import torch

from ctrnetx.errors import InputError
from ctrnetx.models.store import load_model, model_metadata
from ctrnetx.render.silhouette import RobotMeshes, SilhouetteSettings
from ctrnetx.train.selftrain import SelfTrainConfig, _prepare_states, selftrain, selftrain_step


@pytest.fixture(scope="module")
def full_episode(render_episode):
    return render_episode(seed=2001, frames=6, full_view=True)  # whole robot in view


def test_step_gradient_reaches_the_heatmap_head(full_episode, panda):
    from ctrnetx.data.episode import load_episode

    model = load_model(None)
    ep = load_episode(full_episode, panda.joint_names)
    (state,) = _prepare_states(model, [ep], panda, progress=False)
    assert state is not None
    with open(os.path.join(full_episode, "ground_truth.json")) as f:  # start near the truth: independent of the model's accuracy
        state.T = torch.tensor(json.load(f)["T_cam_base"], dtype=torch.float64)
    cfg = SelfTrainConfig(episodes=[full_episode], out="unused")
    loss, record, T_new = selftrain_step(model, panda, RobotMeshes(panda, SilhouetteSettings()), state, np.arange(4), cfg)
    assert not record.get("skipped") and 0.0 <= record["soft_iou"] <= 1.0
    loss.backward()
    g = model.heatmap_head.weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    assert T_new.shape == (4, 4) and torch.isfinite(T_new).all()


def test_loop_writes_model_and_resumes(full_episode, tmp_path):
    out = str(tmp_path / "run")
    r = selftrain(SelfTrainConfig(episodes=[full_episode], out=out, steps=2, frames_per_step=6, checkpoint_every=1), progress=False)
    assert r["steps"] == 2 and r["episodes_used"] == 1
    meta = model_metadata(os.path.join(out, "model.safetensors"))
    assert meta["selftrain_episodes"] == [os.path.abspath(full_episode)] and meta["step"] == 2
    before = load_model(None).state_dict()["heatmap_head.weight"]
    after = load_model(os.path.join(out, "model.safetensors")).state_dict()["heatmap_head.weight"]
    assert not torch.equal(before, after)
    with open(os.path.join(out, "metrics.jsonl"), "a") as f:  # a step logged after the last checkpoint, then a crash
        f.write(json.dumps({"step": 3, "lost": True}) + "\n")
    selftrain(SelfTrainConfig(episodes=[full_episode], out=out, steps=3, frames_per_step=6, checkpoint_every=1), progress=False)
    with open(os.path.join(out, "metrics.jsonl")) as f:
        lines = [json.loads(line) for line in f]
    assert [r["step"] for r in lines] == [1, 2, 3] and not any(r.get("lost") for r in lines)
    with pytest.raises(InputError, match="other settings"):
        selftrain(SelfTrainConfig(episodes=[full_episode], out=out, steps=3, frames_per_step=6, lr=1.0), progress=False)


def test_step_with_the_robot_outside_the_view_is_skipped(full_episode, panda):
    from ctrnetx.data.episode import load_episode

    model = load_model(None)
    ep = load_episode(full_episode, panda.joint_names)
    (state,) = _prepare_states(model, [ep], panda, progress=False)
    state.T = state.T.clone()
    state.T[2, 3] = -5.0  # the robot behind the camera: no silhouette, no gradient
    loss, record, T_new = selftrain_step(model, panda, RobotMeshes(panda, SilhouetteSettings()), state, np.arange(6), SelfTrainConfig(episodes=[full_episode], out="unused"))
    assert record.get("skipped")
    assert torch.equal(T_new, state.T)


def test_pseudo_label_loss_is_zero_at_the_labelled_pose_and_counts_only_masked_keypoints(full_episode, panda):
    from ctrnetx.codecs.heatmap import HeatmapCodec
    from ctrnetx.data.episode import load_episode
    from ctrnetx.train.selftrain import pseudo_label_loss

    ep = load_episode(full_episode, panda.joint_names)
    with open(os.path.join(full_episode, "ground_truth.json")) as f:
        T = torch.tensor(json.load(f)["T_cam_base"], dtype=torch.float64)
    intr, size, codec = ep.intrinsics, (160, 120), HeatmapCodec(4, 8.0)
    kp3d = panda.keypoints(torch.tensor(ep.joints[:2]), "ctrnetx")
    p = kp3d @ T[:3, :3].T + T[:3, 3]
    uv = torch.stack([intr.fx * p[..., 0] / p[..., 2] + intr.cx, intr.fy * p[..., 1] / p[..., 2] + intr.cy], -1)
    uv_in = (uv + 0.5) * (size[0] / intr.width) - 0.5
    heatmaps = codec.encode(uv_in.float(), torch.ones(uv.shape[:2], dtype=torch.bool), (40, 30))
    everywhere = np.ones((2, 60, 80), np.float32)
    loss, n = pseudo_label_loss(heatmaps, codec, kp3d, T, intr, size, everywhere)
    assert n == 2 * kp3d.shape[1] and loss.item() < 1e-8  # every keypoint of this full view is in the image
    moved = T.clone()
    moved[0, 3] += 0.05
    assert pseudo_label_loss(heatmaps, codec, kp3d, moved, intr, size, everywhere)[0].item() > 1e-3
    nowhere = np.zeros((2, 60, 80), np.float32)
    assert pseudo_label_loss(heatmaps, codec, kp3d, moved, intr, size, nowhere)[1] == 0
    # unlabelled keypoints are held to the teacher's heatmaps: no loss while they agree, some when not
    assert pseudo_label_loss(heatmaps, codec, kp3d, moved, intr, size, nowhere, teacher_heatmaps=heatmaps)[0].item() < 1e-12
    assert pseudo_label_loss(heatmaps, codec, kp3d, moved, intr, size, nowhere, teacher_heatmaps=torch.zeros_like(heatmaps))[0].item() > 1e-4


def test_episode_masks_are_read_at_the_mask_size_and_missing_ones_are_a_clear_error(full_episode, panda, tmp_path):
    import shutil

    import cv2

    from ctrnetx.data.episode import load_episode
    from ctrnetx.train.selftrain import episode_masks

    ep = load_episode(full_episode, panda.joint_names)
    m = episode_masks(ep, 60, 80)
    raw = cv2.imread(ep.mask_path(2), cv2.IMREAD_UNCHANGED) > 0
    assert m.shape == (6, 60, 80) and 0.0 <= m.min() and m.max() <= 1.0
    assert abs(m[2].mean() - raw.mean()) < 0.01 and raw.mean() > 0.01  # area-averaged: same robot fraction
    (state,) = _prepare_states(load_model(None), [ep], panda, progress=False, mask_source="episode")
    h, w = state.teacher_masks.shape[1:]
    independent = cv2.resize(raw.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    assert np.allclose(state.teacher_masks[2], independent, atol=1e-6)  # the episode's own mask, at the network's mask size
    assert not np.allclose(state.teacher_masks[2], state.teacher_masks[0])  # per frame, not one mask for all
    copy = str(tmp_path / "ep")
    shutil.copytree(full_episode, copy)
    os.remove(os.path.join(copy, "masks", os.path.basename(ep.mask_path(3))))
    with pytest.raises(InputError, match="mask not found"):
        episode_masks(load_episode(copy, panda.joint_names), 60, 80)
    with pytest.raises(InputError, match="unknown mask source"):
        selftrain(SelfTrainConfig(episodes=[full_episode], out=str(tmp_path / "r"), mask_source="sam"), progress=False)
    # a synthetic episode's masks/ are its ground truth: refused unless asked for by name
    with pytest.raises(InputError, match="ground_truth.json"):
        selftrain(SelfTrainConfig(episodes=[full_episode], out=str(tmp_path / "r2"), mask_source="episode"), progress=False)


def test_a_diverged_solve_does_not_become_the_episode_estimate():
    from ctrnetx.train.selftrain import keeps_pose

    cfg = SelfTrainConfig(episodes=["unused"], out="unused")  # 4 % of the diagonal: 16 px at 320x240
    assert keeps_pose({"reprojection_px": 6.0}, 320, 240, cfg)
    assert not keeps_pose({"reprojection_px": 641820.8}, 320, 240, cfg)
    assert not keeps_pose({"reprojection_px": 17.0}, 320, 240, cfg) and keeps_pose({"reprojection_px": 17.0}, 640, 480, cfg)
    assert not keeps_pose({"skipped": True}, 320, 240, cfg)
