"""Self-training by pseudo-labels: the labels follow the episode's pose (inlier detections kept,
missed keypoints filled in at the projection, out-of-frame ones taught "no peak", episodes that fit
no pose skipped), augmented samples move labels with the image, and the loop writes a model and
resumes."""

import dataclasses
import json
import os

import numpy as np
import pytest
import torch

from ctrnetx.data.augment import AugmentConfig
from ctrnetx.data.episode import load_episode
from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.errors import InputError
from ctrnetx.models.store import load_model, model_metadata
from ctrnetx.geometry.intrinsics import project_with_depth
from ctrnetx.pipeline.detect import Detections
from ctrnetx.train.pseudo_labels import PseudoLabelConfig, PseudoLabelDataset, label_episode, selftrain_labels


@pytest.fixture(scope="module")
def episode_dir(render_episode):
    return render_episode(seed=2001, frames=6, full_view=True)


def _true_detections(ep, panda, rng, keypoint_set="dense"):
    """Detections at the true projections (0.5 px noise), full masks, all parts visible; the true pose."""
    with open(os.path.join(ep.root, "ground_truth.json")) as f:
        T = np.asarray(json.load(f)["T_cam_base"])
    kp3d = panda.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), keypoint_set).numpy()
    uv, _ = project_with_depth(T, ep.intrinsics.K, kp3d)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    n, k = uv.shape[:2]
    det = Detections(uv, np.full((n, k), 0.9, np.float32), np.ones((n, len(panda.part_names)), np.float32), np.ones((n, 60, 80), np.float32))
    return det, T, kp3d


def test_labels_keep_inliers_fill_in_missed_keypoints_and_teach_no_peak_outside(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    rng = np.random.default_rng(0)
    det, T, kp3d = _true_detections(ep, panda, rng)
    # the detections of keypoints 3 and 7 are 60 px off in every frame (the teacher missed them)
    det.uv[:, [3, 7]] += 60.0
    cfg = PseudoLabelConfig(episodes=[], out="unused", fill_weight=0.3, outline=False)  # the pose from the keypoints alone
    lab, rec = label_episode(ep, panda, "dense", list(panda.part_names), det, cfg)
    assert lab is not None and "skipped" not in rec
    uv_true, z = project_with_depth(T, ep.intrinsics.K, kp3d)
    inside = (uv_true[..., 0] >= 0) & (uv_true[..., 0] < 320) & (uv_true[..., 1] >= 0) & (uv_true[..., 1] < 240)
    good = inside.copy()
    good[:, [3, 7]] = False
    assert (lab.weight[good] == 1.0).all()  # every in-frame detection that fits the pose is a label
    err_label = np.linalg.norm(lab.uv[good] - uv_true[good], axis=-1)
    err_det = np.linalg.norm(det.uv[good] - uv_true[good], axis=-1)
    assert err_label.mean() < 0.5 * err_det.mean()  # ... at the projection, where the pose averaged the noise away
    lab_d, _ = label_episode(ep, panda, "dense", list(panda.part_names), det, dataclasses.replace(cfg, label_at="detection"))
    assert np.abs(lab_d.uv[good] - det.uv[good]).max() < 1e-3  # or at the detection
    missed = inside[:, [3, 7]]
    assert missed.any() and np.allclose(lab.weight[:, [3, 7]][missed], 0.3)  # the wrong ones are filled in
    assert np.linalg.norm(lab.uv[:, [3, 7]][missed] - uv_true[:, [3, 7]][missed], axis=-1).max() < 3.0  # ... near the truth
    assert rec["detected"] == int(good.sum())
    assert lab.in_frame[inside].all()


def test_keypoints_the_teacher_missed_are_labelled_where_the_rendered_robot_shows_them(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    det, T, kp3d = _true_detections(ep, panda, np.random.default_rng(2), keypoint_set="ctrnetx")
    with open(os.path.join(ep.root, "ground_truth.json")) as f:
        frames = json.load(f)["frames"]
    shown = np.array([np.array(fr["keypoints"]["ctrnetx"]["in_frame"]) & ~np.array(fr["keypoints"]["ctrnetx"]["occluded"]) for fr in frames])
    missed = np.zeros(shown.shape, dtype=bool)
    missed[:, 1::3] = True
    det.uv[missed] += 60.0  # the teacher is far off on every third keypoint
    cfg = PseudoLabelConfig(episodes=[], out="unused", outline=False)
    plain, _ = label_episode(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    assert (plain.weight[missed & shown] == 0).all()  # by default a missed keypoint gets no label
    lab, rec = label_episode(ep, panda, "ctrnetx", list(panda.part_names), det, dataclasses.replace(cfg, render_weight=0.5))
    rendered = lab.weight == 0.5
    assert rec["rendered"] == int(rendered.sum()) and not (rendered & ~missed).any()  # only keypoints the teacher missed
    uv_true, _ = project_with_depth(T, ep.intrinsics.K, kp3d)
    assert np.linalg.norm(lab.uv[rendered] - uv_true[rendered], axis=-1).max() < 3.0  # ... at their projection
    # the render at the episode pose agrees with the generator's own visibility test on most of them
    assert (rendered[missed] == shown[missed]).mean() > 0.75 and rendered.sum() >= 0.7 * (missed & shown).sum()
    assert np.array_equal(lab.weight[~missed], plain.weight[~missed])


def test_frames_whose_keypoints_the_teacher_missed_are_drawn_more_often(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    det, _, _ = _true_detections(ep, panda, np.random.default_rng(3))
    det.uv[:2] += 60.0  # the teacher is far off on every keypoint of frames 0 and 1
    det.uv[2, ::2] += 60.0  # ... and on half of frame 2's
    cfg = PseudoLabelConfig(episodes=[], out="unused", outline=False, render_weight=1.0)
    lab, _ = label_episode(ep, panda, "dense", list(panda.part_names), det, cfg)
    assert lab is not None and lab.missed.shape == (len(ep),)
    assert lab.missed[0] == 1.0 and lab.missed[1] == 1.0 and 0.3 < lab.missed[2] < 0.7 and (lab.missed[3:] == 0).all()
    data = PseudoLabelDataset([ep], [lab], (256, 192), None)
    assert data.draw_probabilities(0.0) is None  # no gain: every labelled frame alike
    p = data.draw_probabilities(3.0)
    frames = [i for _, _, i in data.items]
    by_frame = dict(zip(frames, p))
    assert np.isclose(p.sum(), 1.0) and np.isclose(by_frame[0] / by_frame[3], 4.0)  # 1 + 3 x all missed
    assert np.isclose(by_frame[2] / by_frame[3], 1.0 + 3.0 * lab.missed[2])
    no_share = dataclasses.replace(lab, missed=None)  # labels saved before the share existed
    assert PseudoLabelDataset([ep], [no_share], (256, 192), None).draw_probabilities(3.0) is None


def test_the_mask_target_can_be_the_robot_rendered_at_the_episode_pose(episode_dir, panda):
    """The teacher's masks are wrong (the whole frame is robot); with `mask_target="rendered"` the
    mask targets are the robot's silhouette under the episode pose, which matches the true masks."""
    from ctrnetx.eval.metrics import mask_iou
    from ctrnetx.train.selftrain import episode_masks

    ep = load_episode(episode_dir, panda.joint_names)
    det, _, _ = _true_detections(ep, panda, np.random.default_rng(3))
    true = episode_masks(ep, 60, 80) > 0.5
    cfg = PseudoLabelConfig(episodes=[], out="unused", outline=False)
    plain, rec_plain = label_episode(ep, panda, "dense", list(panda.part_names), det, cfg)
    assert rec_plain["mask_target"] == "teacher" and np.array_equal(plain.mask, det.mask_prob)
    lab, rec = label_episode(ep, panda, "dense", list(panda.part_names), det, dataclasses.replace(cfg, mask_target="rendered"))
    assert rec["mask_target"] == "rendered" and lab.mask.shape == det.mask_prob.shape
    assert 0.0 <= lab.mask.min() and lab.mask.max() <= 1.0
    iou = [mask_iou(lab.mask[t] > 0.5, true[t]) for t in range(len(ep))]
    assert min(iou) > 0.8, iou
    assert max(mask_iou(plain.mask[t] > 0.5, true[t]) for t in range(len(ep))) < 0.5
    assert np.array_equal(lab.weight, plain.weight)  # the keypoint labels do not change


def test_an_unknown_mask_target_is_refused(episode_dir, panda, tmp_path):
    ep = load_episode(episode_dir, panda.joint_names)
    with pytest.raises(InputError, match="mask target"):
        selftrain_labels(PseudoLabelConfig(episodes=[episode_dir], out=str(tmp_path / "run"), mask_target="teacher's"), [ep], progress=False)


def test_a_keypoint_projected_outside_the_image_gets_no_peak(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    det, T, kp3d = _true_detections(ep, panda, np.random.default_rng(1))
    # crop the camera: only the left half of the image stays, the right half's keypoints leave it
    ep = dataclasses.replace(ep, intrinsics=ep.intrinsics.cropped(0, 0, 160, 240))
    uv_true, _ = project_with_depth(T, ep.intrinsics.K, kp3d)
    det.mask_prob = det.mask_prob[:, :, :40]
    far = uv_true[..., 0] > 160 + 0.03 * np.hypot(160, 240)
    assert far.any() and (~far).sum() > 4 * len(ep)
    lab, rec = label_episode(ep, panda, "dense", list(panda.part_names), det, PseudoLabelConfig(episodes=[], out="unused"))
    assert lab is not None
    assert (~lab.in_frame[far]).all() and (lab.weight[far] == 1.0).all()
    assert rec["out_of_frame"] == int(far.sum())


def test_labels_under_the_outline_pose_do_not_inherit_the_detectors_bias(episode_dir, panda):
    """Detections pushed 10 px away from the robot's centre in every frame (a biased detector: the
    keypoints alone put the robot too close). The outline pose ignores the bias, so the labels sit
    near the true projections although the detections are 10 px off, an error the looser outline
    limit accepts; the keypoint pose inherits the bias."""
    ep = load_episode(episode_dir, panda.joint_names)
    det, T, kp3d = _true_detections(ep, panda, np.random.default_rng(6))
    uv_true, _ = project_with_depth(T, ep.intrinsics.K, kp3d)
    away = det.uv - det.uv.mean(1, keepdims=True)
    det.uv = det.uv + 10.0 * away / np.linalg.norm(away, axis=-1, keepdims=True)
    errors, records = {}, {}
    for outline in (True, False):
        cfg = PseudoLabelConfig(episodes=[], out="unused", label_radius=0.04, outline=outline)
        lab, rec = label_episode(ep, panda, "dense", list(panda.part_names), det, cfg)
        assert lab is not None, rec
        assert rec["pose"] == ("outline" if outline else "keypoints")
        labelled = (lab.weight == 1.0) & lab.in_frame
        errors[outline] = np.median(np.linalg.norm(lab.uv[labelled] - uv_true[labelled], axis=-1))
        records[outline] = rec
    assert errors[True] < 2.0 and errors[True] < 0.5 * errors[False], errors
    assert records[True]["reprojection_median_px"] > 0.02 * 400  # above the keypoint limit: only the outline's admits it


def test_detections_that_fit_no_pose_give_no_labels(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    det, _, _ = _true_detections(ep, panda, np.random.default_rng(2))
    det.uv = np.random.default_rng(3).uniform(0, 240, det.uv.shape)  # noise, no robot
    lab, rec = label_episode(ep, panda, "dense", list(panda.part_names), det, PseudoLabelConfig(episodes=[], out="unused"))
    assert lab is None and "skipped" in rec
    # good detections with 3 px noise, but a limit tighter than their error: skipped, and the record says why
    det, _, _ = _true_detections(ep, panda, np.random.default_rng(4))
    det.uv += np.random.default_rng(5).normal(0, 3.0, det.uv.shape)
    lab, rec = label_episode(ep, panda, "dense", list(panda.part_names), det, PseudoLabelConfig(episodes=[], out="unused", max_episode_error=0.001, max_outline_episode_error=0.001))
    assert lab is None and rec["skipped"].startswith("median reprojection error") and "% of the diagonal" in rec["skipped"]


def test_augmented_samples_move_labels_with_the_image(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    det, _, _ = _true_detections(ep, panda, np.random.default_rng(4))
    lab, _ = label_episode(ep, panda, "dense", list(panda.part_names), det, PseudoLabelConfig(episodes=[], out="unused"))
    plain = PseudoLabelDataset([ep], [lab], (256, 192), None)[0]
    shifted = PseudoLabelDataset([ep], [lab], (256, 192), AugmentConfig(scale=(1.0, 1.0), shift=0.1, rotate_deg=0.0, p_geometric=1.0, p_photometric=0.0, p_cutout=0.0, p_grayscale=0.0))[0]
    keep = plain["in_frame"] & shifted["in_frame"] & (plain["weight"] > 0)
    d = shifted["uv"][keep] - plain["uv"][keep]
    assert keep.sum() > 5 and torch.allclose(d, d[0].expand_as(d), atol=1e-3) and d[0].norm() > 1.0  # one shift for all labels
    # the image moved by the same shift: compare a patch around a label
    u, v = plain["uv"][keep][0].round().long().tolist()
    du, dv = d[0].round().long().tolist()
    if 8 <= u < 248 and 8 <= v < 184 and 8 <= u + du < 248 and 8 <= v + dv < 184:
        a = plain["image"][:, v - 4 : v + 4, u - 4 : u + 4]
        b = shifted["image"][:, v + dv - 4 : v + dv + 4, u + du - 4 : u + du + 4]
        assert (a - b).abs().mean() < 0.1


def test_loop_writes_a_model_resumes_and_refuses_other_settings(episode_dir, panda, tmp_path):
    ep = load_episode(episode_dir, panda.joint_names)
    out = str(tmp_path / "run")
    cfg = PseudoLabelConfig(episodes=[episode_dir], out=out, rounds=1, steps_per_round=2, batch_size=2, checkpoint_every=1, min_labels_per_frame=1.0, min_episode_keypoints=6)
    r = selftrain_labels(cfg, [ep], progress=False)
    assert r["rounds"][0]["episodes_labelled"] == 1, r  # the built-in model labels this episode (a regression shows red)
    meta = model_metadata(os.path.join(out, "model.safetensors"))
    assert meta["selftrain_episodes"] == [os.path.abspath(episode_dir)] and meta["method"] == "labels"
    assert os.path.exists(os.path.join(out, "labels_0.npz")) and json.load(open(os.path.join(out, "labels_0.json")))[0]["episode"] == ep.root
    before = load_model(None).state_dict()["heatmap_head.weight"]
    after = load_model(os.path.join(out, "model.safetensors")).state_dict()["heatmap_head.weight"]
    assert not torch.equal(before, after)
    with open(os.path.join(out, "metrics.jsonl"), "a") as f:  # a step logged after the last checkpoint, then a crash
        f.write(json.dumps({"round": 1, "step": 5, "lost": True}) + "\n")
    r2 = selftrain_labels(dataclasses.replace(cfg, rounds=2), [ep], progress=False)  # resumes: one more round
    with open(os.path.join(out, "metrics.jsonl")) as f:
        assert not any(json.loads(line).get("lost") for line in f)
    assert [x["round"] for x in r2["rounds"]] == [1] and os.path.exists(os.path.join(out, "labels_1.npz"))
    with pytest.raises(InputError, match="other settings"):
        selftrain_labels(dataclasses.replace(cfg, lr=1.0), [ep], progress=False)


def test_the_final_model_can_be_blended_with_the_starting_one(episode_dir, panda, tmp_path):
    ep = load_episode(episode_dir, panda.joint_names)
    out = str(tmp_path / "run")
    cfg = PseudoLabelConfig(episodes=[episode_dir], out=out, rounds=1, steps_per_round=2, batch_size=2, checkpoint_every=1, min_labels_per_frame=1.0, min_episode_keypoints=6, blend_start=0.25)
    r = selftrain_labels(cfg, [ep], progress=False)
    assert r["model"] == os.path.join(out, "model.safetensors")
    key = "heatmap_head.weight"
    start = load_model(None).state_dict()[key].double()
    trained = load_model(os.path.join(out, "model_selftrained.safetensors")).state_dict()[key].double()
    blended = load_model(r["model"]).state_dict()[key].double()
    assert not torch.equal(start, trained)
    assert torch.allclose(blended, 0.25 * start + 0.75 * trained, atol=1e-6)
    assert model_metadata(r["model"])["blend_start"] == 0.25
    r2 = selftrain_labels(dataclasses.replace(cfg, blend_start=0.5), [ep], progress=False)  # a finished run blends again, from the same self-trained model
    again = load_model(r2["model"]).state_dict()[key].double()
    assert torch.allclose(again, 0.5 * start + 0.5 * trained, atol=1e-6)
    r3 = selftrain_labels(dataclasses.replace(cfg, blend_start=0.0), [ep], progress=False)  # ... and without a blend gives the self-trained model back
    assert torch.equal(load_model(r3["model"]).state_dict()[key].double(), trained)
    with pytest.raises(InputError, match="blend start"):  # refused before any training
        selftrain_labels(dataclasses.replace(cfg, out=str(tmp_path / "run2"), blend_start=1.0), [ep], progress=False)
    assert not os.path.exists(tmp_path / "run2")


def test_refinement_that_cannot_run_keeps_the_plain_pose(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    det, _, _ = _true_detections(ep, panda, np.random.default_rng(5))
    det.mask_prob = np.zeros_like(det.mask_prob)  # no robot in any mask: nothing to refine against
    cfg = PseudoLabelConfig(episodes=[], out="unused", out_of_frame_weight=0.0)
    plain, _ = label_episode(ep, panda, "dense", list(panda.part_names), det, cfg)
    refined, rec = label_episode(ep, panda, "dense", list(panda.part_names), det, cfg, refine=True)
    assert rec["refine"]["frames"] == 0
    assert np.array_equal(plain.weight, refined.weight) and np.allclose(plain.uv, refined.uv)


def test_synthetic_frames_mix_into_batches_and_the_fraction_is_checked(episode_dir, panda, tmp_path):
    ep = load_episode(episode_dir, panda.joint_names)
    src = str(tmp_path / "src")
    generate(SynthJob(src, 4, seed=5, workers=1), config_from_options("full", 320, 240, 1), progress=False)
    cfg = PseudoLabelConfig(episodes=[episode_dir], out=str(tmp_path / "run"), rounds=1, steps_per_round=1, batch_size=2, min_labels_per_frame=1.0, min_episode_keypoints=6, source=[src])
    r = selftrain_labels(cfg, [ep], progress=False)
    assert r["rounds"][0]["episodes_labelled"] == 1, r
    before = load_model(None).state_dict()["heatmap_head.weight"]
    after = load_model(os.path.join(cfg.out, "model.safetensors")).state_dict()["heatmap_head.weight"]
    assert not torch.equal(before, after)  # a step was taken on the mixed batch
    with pytest.raises(InputError, match="source fraction"):
        selftrain_labels(dataclasses.replace(cfg, out=str(tmp_path / "run2"), source_fraction=1.0), [ep], progress=False)
    with pytest.raises(InputError, match="no labelled frames|not a synthetic dataset"):
        selftrain_labels(dataclasses.replace(cfg, out=str(tmp_path / "run3"), source=[str(tmp_path)]), [ep], progress=False)


def test_masks_grow_frame_by_frame_for_long_episodes():
    from ctrnetx.train.pseudo_labels import grow_masks

    masks = np.zeros((300, 20, 30), dtype=bool)  # more frames than OpenCV has channels
    masks[7, 10, 15] = True
    grown = grow_masks(masks)
    assert grown.shape == masks.shape and grown.dtype == bool
    assert grown[7, 8:13, 13:18].all() and grown[7].sum() == 25 and grown.sum() == 25  # a 5x5 square, in its own frame only


def test_calibrate_adapt_self_trains_on_the_episode_and_returns_that_model(episode_dir, tmp_path):
    from pathlib import Path

    from ctrnetx.cli import _adapt_to_episode

    path = _adapt_to_episode(Path(episode_dir), tmp_path / "adapt", None, steps=1, source_frames=2)
    assert path == str(tmp_path / "adapt" / "model.safetensors") and os.path.exists(path)
    meta = model_metadata(path)
    assert meta["selftrain_episodes"] == [os.path.abspath(episode_dir)] and int(meta["round"]) == 5
    with open(tmp_path / "adapt" / "config.json") as f:
        assert json.load(f)["source"] == [str(tmp_path / "adapt" / "source")]  # synthetic frames rendered for it
