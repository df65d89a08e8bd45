"""Calibration logic on synthetic episodes with oracle detections (ground-truth projections plus
noise and outliers), so the geometry is tested apart from the network."""


import dataclasses

import numpy as np
import pytest
import torch

from ctrnetx.data.episode import load_episode
from ctrnetx.eval.episode_eval import episode_errors, load_ground_truth
from ctrnetx.pipeline.calibrate import (
    CalibrationConfig,
    calibrate_from_detections,
    combine_poses,
    frame_verdict,
)
from ctrnetx.pipeline.detect import Detections


@pytest.fixture(scope="module")
def episode_dir(render_episode):
    return render_episode(seed=11, frames=12)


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
    records = cal.frame_records()
    assert len(records) == len(ep) and cal.used.shape == (len(ep), len(panda.keypoint_set("ctrnetx")))
    assert [r["used"] for r in records] == cal.used.tolist()
    if mode == "batch":
        assert cal.summary["uncertainty"]["std_translation_m"] < 0.02
        assert "bootstrap_std_translation_m" in cal.summary["uncertainty"]
    else:
        assert all(("T_cam_base" in f) for f in records) and len(cal.T_frames) == len(ep)


def test_no_usable_keypoints_gives_a_reason(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, _ = _oracle(ep, gt, panda, 0.5, 0.0)
    det.confidence[:] = 0.0
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig())
    assert cal.T_cam_base is None and "at least 4" in cal.summary["reason"]
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(mode="single"))
    assert cal.T_cam_base is None and all(f["T_cam_base"] is None and f["reason"] for f in cal.frame_records())


def test_single_mode_flags_frames_on_weak_keypoints_and_pools_the_others(episode_dir, panda):
    """Most frames rest on keypoints of low confidence, all shifted 40 px (a detector fooled the same
    way in each): those frames are doubtful, and the episode pose of single mode pools the usable
    frames only; pooling all would follow the shifted majority."""
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.3, 0.0)
    weak = np.arange(len(ep)) < 7
    det.uv[weak, :, 0] += 40.0
    det.confidence[weak] = np.where(det.confidence[weak] > 0.5, 0.2, det.confidence[weak])
    cfg = CalibrationConfig(mode="single", bootstrap=0, outline=False)
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    labels = [v["label"] for v in cal.frame_verdicts]
    assert labels == ["doubtful"] * 7 + ["usable"] * (len(ep) - 7)
    assert cal.summary["frame_verdicts"] == {"usable": len(ep) - 7, "doubtful": 7, "edge_share_measured": False, "consensus_measured": True, "carried_from_frame_before": 0}
    # the consensus is that of the frames the other cues trust, not of the shifted majority
    assert all(v["consensus_m"] < 0.01 for v in cal.frame_verdicts[7:]) and all(v["consensus_m"] > 0.03 for v in cal.frame_verdicts[:7])
    assert cal.summary["combined_from"] == "usable frames"
    assert "confidence" in cal.frame_records()[0]["verdict"]["reasons"][0]
    assert episode_errors(cal.T_cam_base, T_true, panda, ep.joints)["add_m"] < 0.01
    assert episode_errors(combine_poses([T for T in cal.T_frames if T is not None]), T_true, panda, ep.joints)["add_m"] > 0.03


def test_single_frames_also_get_a_candidate_without_the_tool_parts_keypoints(episode_dir, panda):
    """A foreign tool biases the keypoints next to it (the end effector's, 12 px off, inside the
    RANSAC radius). Each frame then has a second candidate pose, solved without them (re-selection
    does not bring them back), nearer the truth than the one on all keypoints. Only the outline
    chooses, so without it (or with the check off) there is one candidate per frame; with it the
    frame records say which candidate each pose rests on."""
    from ctrnetx.pipeline.calibrate import _frame_candidates

    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.3, 0.0)
    kps = panda.keypoint_set("ctrnetx")
    tool = np.array([p == panda.tool_part for p in kps.parts])
    assert panda.tool_part == "end_effector" and tool.sum() == 6
    det.uv[:, tool] += np.array([12.0, -6.0])
    kp3d = panda.keypoints(torch.as_tensor(ep.joints), "ctrnetx").numpy()
    selected = det.confidence > 0.5
    K, w, h = ep.intrinsics.K, ep.intrinsics.width, ep.intrinsics.height
    args = (panda, kps, kp3d, det, selected, K, None, w, h, 16.0)
    reasons = [None] * len(ep)
    cands = _frame_candidates(*args, CalibrationConfig(mode="single"), reasons)
    assert all(len(c) == 2 for c in cands) and reasons == [None] * len(ep)
    assert all(c[0][0] == "all keypoints" and c[1][0] == "without end_effector" for c in cands)
    assert all((c[0][2] & tool).any() and not (c[1][2] & tool).any() for c in cands)
    err = lambda T, i: episode_errors(T, T_true, panda, ep.joints[i:i + 1])["add_m"]  # noqa: E731
    assert np.median([err(c[1][1], i) for i, c in enumerate(cands)]) < 0.5 * np.median([err(c[0][1], i) for i, c in enumerate(cands)])
    for cfg in (CalibrationConfig(mode="single", outline=False), CalibrationConfig(mode="single", frame_without_tool_part=False)):
        assert all(len(c) == 1 for c in _frame_candidates(*args, cfg, reasons))
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(mode="single", bootstrap=0))
    sources = [r["keypoints_from"] for r in cal.frame_records() if r["T_cam_base"] is not None]
    assert len(sources) == len(ep) and set(sources) <= {"all keypoints", "without end_effector"}
    assert cal.summary["frame_outline"]["chosen"] == {s: sources.count(s) for s in set(sources)}
    for i, s in enumerate(sources):
        assert (cal.used[i] & tool).any() == (s == "all keypoints")
    # a frame stops at a candidate with its whole outline on edges within the judge radius (the
    # first wins ties): the second is fitted exactly where the first did not reach 1. Judged
    # within the final search radius, that share is the one the frame's verdict records (without
    # the track, whose fits from the frame before's pose would add to the count)
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(mode="single", bootstrap=0, outline_frame_judge_within_px=0, outline_frame_track=False))
    assert cal.summary["frame_outline"]["judge_within_px"] is None
    whole_first = sum(1 for r in cal.frame_records() if r["keypoints_from"] == "all keypoints" and r["verdict"]["edge_share"] >= 1.0)
    assert whole_first > 0 and cal.summary["frame_outline"]["candidates_fitted"] == 2 * len(ep) - whole_first


def test_single_mode_overlays_draw_each_frames_own_pose_coloured_by_its_verdict(episode_dir, panda, tmp_path):
    from ctrnetx.data.io import read_image
    from ctrnetx.pipeline.overlay import DOUBTFUL_COLOR, OUTLINE_COLOR, write_overlays

    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, _ = _oracle(ep, gt, panda, 0.3, 0.0)
    det.confidence[0] = np.where(det.confidence[0] > 0.5, 0.2, det.confidence[0])  # frame 0: doubtful
    det.confidence[1] = 0.0  # frame 1: no pose
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(mode="single", bootstrap=0, outline=False))
    assert cal.frame_verdicts[0]["label"] == "doubtful" and cal.T_frames[1] is None and cal.frame_verdicts[2]["label"] == "usable"
    out = write_overlays(ep, panda, cal, str(tmp_path), count=len(ep), video=False, progress=False)
    has = lambda img, c: bool(np.all(img == np.array(c, dtype=img.dtype), axis=-1).any())  # noqa: E731
    imgs = [read_image(p) for p in sorted(out["pngs"])[:3]]
    assert has(imgs[0], DOUBTFUL_COLOR) and not has(imgs[0], OUTLINE_COLOR)
    assert not has(imgs[1], DOUBTFUL_COLOR) and not has(imgs[1], OUTLINE_COLOR)
    assert has(imgs[2], OUTLINE_COLOR) and not has(imgs[2], DOUBTFUL_COLOR)


def test_frame_verdict_names_each_cue_below_its_threshold():
    cfg = CalibrationConfig()
    assert frame_verdict(0.5, 0.9, cfg) == {"label": "usable", "reasons": [], "confidence": 0.5, "edge_share": 0.9}
    v = frame_verdict(0.5, 0.4, cfg)
    assert v["label"] == "doubtful" and len(v["reasons"]) == 1 and "outline" in v["reasons"][0]
    assert len(frame_verdict(0.1, 0.4, cfg)["reasons"]) == 2
    assert "edge_share" not in frame_verdict(0.5, None, cfg)
    assert frame_verdict(0.5, 0.9, cfg, consensus_m=0.2)["label"] == "doubtful"
    assert frame_verdict(0.5, 0.9, cfg, consensus_m=0.01) == {"label": "usable", "reasons": [], "confidence": 0.5, "edge_share": 0.9, "consensus_m": 0.01}


def test_a_tracked_frame_after_a_usable_one_is_not_doubtful_for_its_keypoints_confidence():
    """A pose fitted from the usable frame before's pose, whose outline lies on edges, is usable
    despite keypoints of low confidence (or none); its outline, the consensus, or a doubtful
    frame before still make it doubtful. In an episode the chain runs along the track's
    sources, the frame before or (on the pass back) after, and starts at a frame usable on its own."""
    from ctrnetx.pipeline.calibrate import _chained_frame_verdicts

    cfg = CalibrationConfig()
    assert frame_verdict(0.1, 0.97, cfg)["label"] == "doubtful"
    v = frame_verdict(0.1, 0.97, cfg, tracked_from_usable=True)
    assert v["label"] == "usable" and v["carried_from_frame_before"] and v["confidence"] == 0.1
    assert frame_verdict(float("nan"), 0.97, cfg, tracked_from_usable=True)["label"] == "usable"
    assert frame_verdict(float("nan"), 0.97, cfg)["label"] == "doubtful"
    assert frame_verdict(0.1, 0.9, cfg, tracked_from_usable=True)["label"] == "doubtful"  # under frame_tracked_usable_edge_share
    assert frame_verdict(0.1, 0.97, cfg, consensus_m=0.2, tracked_from_usable=True)["label"] == "doubtful"
    T = np.eye(4)
    # frame 0 confident; 1 and 2 tracked with weak keypoints; 3 has no pose; 4 tracked from 2;
    # 5 confident but off the edges; 6 tracked from that doubtful frame
    poses = [T, T, T, None, T, T, T]
    conf = [0.6, 0.1, 0.1, 0.0, 0.1, 0.6, 0.1]
    shares = [0.97, 0.97, 0.97, None, 0.97, 0.3, 0.97]
    labels = [v and v["label"] for v in _chained_frame_verdicts(poses, conf, shares, [None] * 7, {1: 0, 2: 1, 4: 2, 6: 5}, cfg)]
    assert labels == ["usable", "usable", "usable", None, "usable", "doubtful", "doubtful"]
    labels = [v and v["label"] for v in _chained_frame_verdicts(poses, conf, shares, [None] * 7, {2: 1, 4: 2, 6: 5}, cfg)]
    assert labels == ["usable", "doubtful", "doubtful", None, "doubtful", "doubtful", "doubtful"]
    # the pass back: 2 and 1 carried from 4's side, 4 from 5 (now on its edges); 6 from 5 as well
    shares[5] = 0.97
    labels = [v and v["label"] for v in _chained_frame_verdicts(poses, conf, shares, [None] * 7, {1: 2, 2: 4, 4: 5, 6: 5}, cfg)]
    assert labels == ["usable"] * 3 + [None] + ["usable"] * 3
    # two weak frames carried from each other hold each other up no more than either alone
    labels = [v and v["label"] for v in _chained_frame_verdicts(poses, conf, shares, [None] * 7, {1: 2, 2: 1}, cfg)]
    assert labels[1:3] == ["doubtful", "doubtful"]


def test_a_frame_whose_pose_disagrees_with_the_others_is_doubtful(episode_dir, panda):
    """Frame 3's detections are consistent but show the robot 10 cm further right and away than
    it is (a confident, wrong pose): the frame is flagged by how far it lies from the other
    frames' poses, and the episode pose of single mode leaves it out."""
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.3, 0.0)
    T_wrong = T_true.copy()
    T_wrong[:3, 3] += [0.1, 0.0, 0.1]
    pts = panda.keypoints(torch.as_tensor(ep.joints), "ctrnetx").numpy()[3]
    c = pts @ T_wrong[:3, :3].T + T_wrong[:3, 3]
    det.uv[3] = np.stack([ep.intrinsics.fx * c[:, 0] / c[:, 2] + ep.intrinsics.cx, ep.intrinsics.fy * c[:, 1] / c[:, 2] + ep.intrinsics.cy], -1)
    cfg = CalibrationConfig(mode="single", bootstrap=0, outline=False)
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    v = cal.frame_verdicts
    assert v[3]["label"] == "doubtful" and v[3]["consensus_m"] > 0.1 and "other frames' poses" in v[3]["reasons"][0]
    assert all(v[i]["label"] == "usable" and v[i]["consensus_m"] < 0.01 for i in range(len(ep)) if i != 3)
    assert cal.summary["frame_verdicts"]["consensus_measured"] and cal.summary["frame_verdicts"]["doubtful"] == 1
    assert episode_errors(cal.T_cam_base, T_true, panda, ep.joints)["add_m"] < 0.005
    off = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, dataclasses.replace(cfg, frame_doubtful_consensus_m=0.0))
    assert off.frame_verdicts[3]["label"] == "usable"  # 0 turns the cue off


def test_combine_poses_ignores_an_outlier_frame():
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 1.0]
    bad = T.copy()
    bad[:3, 3] += [0.5, 0, 0]
    Ts = [T.copy() for _ in range(5)] + [bad]
    assert np.allclose(combine_poses(Ts), T)


def _projections(ep, T, pts):
    c = pts @ T[:3, :3].T + T[:3, 3]
    return np.stack([ep.intrinsics.fx * c[..., 0] / c[..., 2] + ep.intrinsics.cx, ep.intrinsics.fy * c[..., 1] / c[..., 2] + ep.intrinsics.cy], -1)


def test_keypoint_shrink_undoes_a_detector_that_pulls_keypoints_inwards(episode_dir, panda):
    """Detections at the projections of keypoints halfway to their link's centroid: with
    keypoint_shrink=0.5 the pose is exact again, with 1.0 (points on the mesh) it is not."""
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.0, 0.0)
    shrunk = panda.keypoints(torch.as_tensor(ep.joints), "ctrnetx", shrink=0.5).numpy()
    det.uv = _projections(ep, T_true, shrunk)
    errs = {}
    for s in (0.5, 1.0):
        cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=0, keypoint_shrink=s, outline=False))
        errs[s] = episode_errors(cal.T_cam_base, T_true, panda, ep.joints)["translation_m"]
        assert cal.summary["keypoint_shrink"] == s
    assert errs[0.5] < 1e-4
    assert errs[1.0] > 20 * max(errs[0.5], 1e-4)


def test_keypoint_bootstrap_sees_a_bias_shared_by_each_keypoint_type(episode_dir, panda):
    """A constant 2D offset per keypoint type (as a biased detector gives) is invisible to the
    Jacobian and to the frame bootstrap, not to the keypoint-type bootstrap: the reported sigma
    grows to the size of the error it causes."""
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.3, 0.0)
    rng = np.random.default_rng(3)
    det.uv = det.uv + rng.normal(0, 4.0, (1, det.uv.shape[1], 2))  # (1, K, 2): same offset in every frame
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=40, outline=False))
    u = cal.summary["uncertainty"]
    err = episode_errors(cal.T_cam_base, T_true, panda, ep.joints)["translation_m"]
    assert u["keypoint_bootstrap_std_translation_m"] > 3 * u["std_translation_m"]
    assert u["keypoint_bootstrap_std_translation_m"] > 3 * u["bootstrap_std_translation_m"]
    assert u["sigma_translation_m"] > 0.3 * err


def test_verdict_separates_consistent_from_self_contradicting_evidence(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, _ = _oracle(ep, gt, panda, 0.3, 0.0)
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=30, outline=False))
    assert cal.summary["verdict"]["label"] == "good", cal.summary["verdict"]
    rng = np.random.default_rng(5)
    det.uv = det.uv + rng.normal(0, 25.0, (1, det.uv.shape[1], 2))  # large per-type biases
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=30, reprojection_threshold=0.5, outline=False))
    assert cal.summary["verdict"]["label"] in ("usable", "doubtful"), cal.summary["verdict"]
    assert cal.summary["verdict"]["reasons"]


def test_a_sigma_floor_raises_the_reported_uncertainty_and_the_verdict_follows(episode_dir, panda):
    """`calibrate --adapt` floors the adapted model's 1-sigma at the starting model's: keypoints
    that agree perfectly with the pose they were learnt from must not report it as precise."""
    ep = load_episode(episode_dir, panda.joint_names)
    det, _ = _oracle(ep, load_ground_truth(episode_dir), panda, 0.3, 0.0)
    plain = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=30, outline=False))
    floored = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=30, outline=False, sigma_floor_translation_m=0.03, sigma_floor_rotation_deg=0.5))
    u0, u1 = plain.summary["uncertainty"], floored.summary["uncertainty"]
    assert u0["sigma_translation_m"] < 0.02 and "sigma_source" not in u0 and plain.summary["verdict"]["label"] == "good"
    assert u1["sigma_translation_m"] == 0.03 and u1["sigma_source"] == "floor"
    assert u1["sigma_rotation_deg"] == max(0.5, u0["sigma_rotation_deg"])
    assert u1["evidence_sigma_translation_m"] == u0["sigma_translation_m"]  # what the evidence said stays beside it
    assert floored.summary["verdict"]["label"] == "usable"  # 30 mm: above good (20 mm), below doubtful (50 mm)
    assert np.allclose(floored.T_cam_base, plain.T_cam_base)  # the pose itself does not move


def test_a_pose_that_moved_from_its_reference_reports_at_least_the_move(episode_dir, panda):
    """After `calibrate --adapt` the reported 1-sigma is at least the starting model's plus how far
    the adapted pose moved from the starting model's pose, which the adapted keypoints were learnt from."""
    ep = load_episode(episode_dir, panda.joint_names)
    det, _ = _oracle(ep, load_ground_truth(episode_dir), panda, 0.3, 0.0)
    cfg = CalibrationConfig(bootstrap=30, outline=False)
    plain = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    same = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, dataclasses.replace(cfg, sigma_reference_pose=tuple(plain.T_cam_base.reshape(-1))))
    assert same.summary["uncertainty"]["moved_from_reference_m"] < 1e-6
    assert same.summary["uncertainty"]["sigma_translation_m"] == plain.summary["uncertainty"]["sigma_translation_m"]
    assert same.summary["verdict"]["label"] == plain.summary["verdict"]["label"] == "good"
    ref = plain.T_cam_base.copy()
    ref[:3, 3] += np.array([0.024, 0.0, 0.018])  # 30 mm away, rotation the same
    moved = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, dataclasses.replace(cfg, sigma_floor_translation_m=0.01, sigma_reference_pose=tuple(ref.reshape(-1))))
    u = moved.summary["uncertainty"]
    assert abs(u["moved_from_reference_m"] - 0.03) < 1e-9 and u["moved_from_reference_deg"] < 1e-6
    assert abs(u["sigma_translation_m"] - 0.04) < 1e-9 and u["sigma_source"] == "moved"  # the floor (10 mm) plus the move
    reasons = moved.summary["verdict"]["reasons"]
    assert moved.summary["verdict"]["label"] == "usable" and any("the pose moved 30 mm / 0.0 deg from the one the keypoint model was adapted to" in r for r in reasons), reasons
    assert np.allclose(moved.T_cam_base, plain.T_cam_base)  # the pose itself does not move


def test_zoom_window_frames_a_small_robot_and_leaves_cut_off_or_large_ones():
    """`robot_box` reads the mask at heatmap resolution into image pixels; `zoom_window` crops a
    small, whole robot at the image's aspect ratio with the box at `target` of the crop, inside
    the image, and returns None for a robot that reaches the image's edge or is large already."""
    from ctrnetx.pipeline.detect import ZoomConfig, robot_box, zoom_window

    mask = np.zeros((48, 64), np.float32)
    mask[20:30, 30:40] = 0.9  # cells 30..39 x 20..29: 5 px per cell in a 320x240 image
    box = robot_box(mask, 320, 240)
    assert np.allclose(box, (150, 100, 200, 150), atol=1.0), box
    assert robot_box(np.zeros((48, 64)), 320, 240) is None
    cfg = ZoomConfig()
    x0, y0, w, h = zoom_window(box, 320, 240, cfg)
    assert abs(w / h - 320 / 240) < 0.02
    assert 0 <= x0 <= 150 and 200 <= x0 + w <= 320 and 0 <= y0 <= 100 and 150 <= y0 + h <= 240
    assert abs(max(50 / w, 50 / h) - cfg.target) < 0.02  # the box fills `target` of the crop
    # a box near a corner: the crop moves inside the image rather than past its edge
    x0, y0, w, h = zoom_window((10, 8, 60, 58), 320, 240, cfg)
    assert x0 == 0 and y0 == 0
    assert zoom_window((0, 100, 50, 150), 320, 240, cfg) is None  # touches the left edge: cut off
    assert zoom_window((60, 40, 260, 200), 320, 240, cfg) is None  # spans 67 % already
    tiny = zoom_window((158, 118, 162, 122), 320, 240, cfg)
    assert tiny[2] == round(320 / cfg.max_zoom)  # at most max_zoom closer


def test_search_tiles_cover_the_image_and_a_window_never_zooms_out_or_leaves_it():
    """`search_tiles` cuts the image into crops `zoom` times closer that overlap by about half a
    tile and together cover every pixel; `window_around` frames a box inside the image, between 1x
    and `max_zoom` closer."""
    from ctrnetx.pipeline.detect import search_tiles, window_around

    for w, h, zoom in ((320, 240, 2.5), (1600, 1200, 2.5), (640, 480, 3.0)):
        tiles = search_tiles(w, h, zoom)
        covered = np.zeros((h, w), bool)
        for x0, y0, cw, ch in tiles:
            assert (cw, ch) == (round(w / zoom), round(h / zoom))
            assert 0 <= x0 and x0 + cw <= w and 0 <= y0 and y0 + ch <= h
            covered[y0 : y0 + ch, x0 : x0 + cw] = True
        assert covered.all()
        xs = sorted({t[0] for t in tiles})
        assert max(np.diff(xs)) <= 0.6 * tiles[0][2]  # neighbours share about half a tile
    assert window_around((0, 0, 320, 240), 320, 240, 0.6, 3.0) == (0, 0, 320, 240)  # never farther than the image
    x0, y0, cw, ch = window_around((300, 220, 319, 239), 320, 240, 0.6, 3.0)
    assert (cw, ch) == (107, 80) and x0 + cw == 320 and y0 + ch == 240  # 3x closer at most, inside the image


def test_frame_batches_cover_every_frame_once_in_order_and_a_track_starts_alone():
    """`frame_batches` splits an episode into batches of the given size, in time order, each frame
    once; with a track the first frame comes alone (so the track has a box from the second frame
    on)."""
    from ctrnetx.pipeline.detect import frame_batches

    for n in (0, 1, 2, 8, 9, 17, 40):
        for tracked in (False, True):
            batches = frame_batches(n, 8, tracked)
            assert [i for b in batches for i in b] == list(range(n))
            assert all(1 <= len(b) <= 8 for b in batches)
            if tracked and n > 1:
                assert len(batches[0]) == 1 and len(batches[1]) == min(8, n - 1)
            elif n:
                assert len(batches[0]) == min(8, n)


def test_an_outline_fit_the_keypoints_contradict_is_dropped_and_called_doubtful(episode_dir, panda, monkeypatch):
    """The episode alignment's pose is reported only while it explains about as many of the
    keypoints the keypoint estimate rests on as that estimate (`outline_max_agreement_loss`); a
    fit turned 10 deg away (a wrong fit on a small robot) is dropped, the keypoint estimate
    reported, the verdict doubtful."""
    import cv2

    import ctrnetx.pipeline.outline as outline

    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.3, 0.0)
    fitted = {}

    def fake_align(episode, robot, T0, cfg=None, keypoint_agreement=None, extra_starts=()):
        T = fitted["pose"](T0)
        return T, {"frames": 4, "edge_share_before": 0.9, "edge_share_after": 0.95, "points": 500, "kept": True, "sigma_translation_m": 0.001, "sigma_rotation_deg": 0.1}

    monkeypatch.setattr(outline, "align_outline", fake_align)
    cfg = CalibrationConfig(bootstrap=0)
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(10.0), 0.0]))[0]
    fitted["pose"] = lambda T0: turn @ T0
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    o = cal.summary["outline"]
    assert o["contradicts_keypoints"] and not o["kept"]
    assert o["keypoint_agreement_before"] - o["keypoint_agreement_after"] > cfg.outline_max_agreement_loss
    assert np.allclose(cal.T_cam_base, np.array(o["T_cam_base_keypoints"]))
    assert episode_errors(cal.T_cam_base, T_true, panda, ep.joints)["translation_m"] < 0.005
    assert cal.summary["verdict"]["label"] == "doubtful"
    assert any("two cues disagree" in r for r in cal.summary["verdict"]["reasons"])
    assert not o.get("trusted_over_keypoints")
    shift = np.eye(4)
    shift[0, 3] = 0.001
    fitted["pose"] = lambda T0: shift @ T0  # 1 mm: the keypoints still agree, the fit is reported
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    o = cal.summary["outline"]
    assert o["kept"] and not o.get("contradicts_keypoints")
    assert np.allclose(cal.T_cam_base, shift @ np.array(o["T_cam_base_keypoints"]))
    assert cal.summary["uncertainty"]["sigma_source"] == "outline"


def test_an_outline_on_edges_everywhere_is_reported_although_the_keypoints_contradict_it(episode_dir, panda, monkeypatch):
    """The same fit turned 10 deg away, but with its outline on image edges almost everywhere in
    4 configurations (`outline_trusted_edge_share`): the detections are what is wrong, the fit is
    reported, and the verdict says that the two cues disagree (at best usable). In 2
    configurations, or with a 1-sigma of its own above the doubtful level, it is not trusted:
    dropped as before."""
    import cv2

    import ctrnetx.pipeline.outline as outline

    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, _ = _oracle(ep, gt, panda, 0.3, 0.0)
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(10.0), 0.0]))[0]
    frames, sigma = {"n": 4}, {"t": 0.001}

    def fake_align(episode, robot, T0, cfg=None, keypoint_agreement=None, extra_starts=()):
        return turn @ T0, {"frames": frames["n"], "edge_share_before": 0.9, "edge_share_after": 0.99, "edge_share_within_keep_px_after": 0.97, "points": 500, "kept": True,
                           "sigma_translation_m": sigma["t"], "sigma_rotation_deg": 0.1}

    monkeypatch.setattr(outline, "align_outline", fake_align)
    cfg = CalibrationConfig(bootstrap=0)
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    o = cal.summary["outline"]
    assert o["kept"] and o["trusted_over_keypoints"] and not o.get("contradicts_keypoints")
    assert o["keypoint_agreement_before"] - o["keypoint_agreement_after"] > cfg.outline_max_agreement_loss
    assert np.allclose(cal.T_cam_base, turn @ np.array(o["T_cam_base_keypoints"]))
    assert cal.summary["verdict"]["label"] == "usable"
    assert any("the outline is reported" in r for r in cal.summary["verdict"]["reasons"])
    frames["n"] = 2
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    o = cal.summary["outline"]
    assert o["contradicts_keypoints"] and not o["kept"] and not o.get("trusted_over_keypoints")
    # a fit its own bootstrap does not pin down (1-sigma above the verdict's doubtful level) is not trusted either
    frames["n"], sigma["t"] = 4, 2 * cfg.verdict_doubtful_m
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    assert cal.summary["outline"]["contradicts_keypoints"]
    sigma["t"] = 0.001
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=0, outline_trusted_edge_share=1.01))
    assert cal.summary["outline"]["contradicts_keypoints"]


def test_a_photograph_whose_outline_contradicts_its_keypoints_reports_the_frame_fit(episode_dir, panda, monkeypatch):
    """One frame alone, an outline fit turned 10 deg away that the keypoints contradict: batch
    mode reports the frame's own fit to its outline and keypoints (single mode's pose, near the
    truth here) instead of the keypoint estimate, and says so; with `outline_photo_frame_fit`
    off, or in an episode of many configurations, the keypoint estimate is reported as before."""
    import cv2

    from ctrnetx.pipeline import outline

    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 1.0, 0.0)
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(10.0), 0.0]))[0]

    def fake_align(episode, robot, T0, cfg=None, keypoint_agreement=None, extra_starts=()):
        return turn @ T0, {"frames": len(outline.distinct_configurations(episode.joints)), "edge_share_before": 0.6, "edge_share_after": 0.7,
                           "edge_share_within_keep_px_after": 0.6, "points": 500, "kept": True, "sigma_translation_m": 0.001, "sigma_rotation_deg": 0.1}

    monkeypatch.setattr(outline, "align_outline", fake_align)
    one = dataclasses.replace(ep, image_names=ep.image_names[3:4], joints=ep.joints[3:4])
    det1 = Detections(det.uv[3:4], det.confidence[3:4], det.part_prob[3:4], det.mask_prob[3:4])
    cal = calibrate_from_detections(one, panda, "ctrnetx", list(panda.part_names), det1, CalibrationConfig(bootstrap=0))
    o = cal.summary["outline"]
    assert o["contradicts_keypoints"] and o["reported"] == "frame fit"
    assert not np.allclose(cal.T_cam_base, o["T_cam_base_keypoints"]) and not np.allclose(cal.T_cam_base, o["T_cam_base_outline"])
    assert episode_errors(cal.T_cam_base, T_true, panda, one.joints)["add_m"] < 0.01
    assert cal.summary["verdict"]["label"] == "doubtful" and "the frame's own fit to both is reported" in " ".join(cal.summary["verdict"]["reasons"])
    cal = calibrate_from_detections(one, panda, "ctrnetx", list(panda.part_names), det1, CalibrationConfig(bootstrap=0, outline_photo_frame_fit=False))
    assert cal.summary["outline"]["reported"] == "keypoint estimate" and np.allclose(cal.T_cam_base, cal.summary["outline"]["T_cam_base_keypoints"])
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=0, outline_trusted_edge_share=1.01))
    assert cal.summary["outline"]["reported"] == "keypoint estimate" and np.allclose(cal.T_cam_base, cal.summary["outline"]["T_cam_base_keypoints"])


def test_single_frames_give_the_episode_alignment_one_more_start(episode_dir, panda):
    """Batch mode's outline starts include single mode's poses of one frame per configuration,
    combined (`outline_frames_start`): from good detections that start lies near the truth; with
    fewer than 3 frames that have keypoints there is none, unless the episode has fewer
    configurations than that (a photograph), whose start is then the frame's own fit."""
    from ctrnetx.pipeline.calibrate import _frames_start
    from ctrnetx.pipeline.visibility import decide

    ep = load_episode(episode_dir, panda.joint_names)
    gt = load_ground_truth(episode_dir)
    det, T_true = _oracle(ep, gt, panda, 0.5, 0.1)
    cfg = CalibrationConfig(bootstrap=0)
    kps = panda.keypoint_set("ctrnetx")
    kp3d = panda.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "ctrnetx").numpy()
    vis = decide("builtin", list(panda.part_names), det.part_prob, list(kps.parts), det.confidence, cfg.part_threshold, cfg.confidence_threshold)
    w, h = ep.intrinsics.width, ep.intrinsics.height
    thr = cfg.reprojection_threshold * np.hypot(w, h)
    T = _frames_start(ep, panda, kps, kp3d, det, vis.keypoint_ok, ep.intrinsics.K, ep.distortion, w, h, thr, cfg, None)
    assert T is not None and episode_errors(T, T_true, panda, ep.joints)["add_m"] < 0.01
    few = vis.keypoint_ok.copy()
    few[2:] = False
    assert _frames_start(ep, panda, kps, kp3d, det, few, ep.intrinsics.K, ep.distortion, w, h, thr, cfg, None) is None
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, cfg)
    assert "single frames" in [r["start"] for r in cal.summary["outline"]["starts"]]
    cal = calibrate_from_detections(ep, panda, "ctrnetx", list(panda.part_names), det, CalibrationConfig(bootstrap=0, outline_frames_start=False))
    assert "single frames" not in [r["start"] for r in cal.summary["outline"]["starts"]]
    # one frame alone: its own fit is the start, and without keypoints there is none
    one = dataclasses.replace(ep, image_names=ep.image_names[3:4], joints=ep.joints[3:4])
    det1 = Detections(det.uv[3:4], det.confidence[3:4], det.part_prob[3:4], det.mask_prob[3:4])
    T1 = _frames_start(one, panda, kps, kp3d[3:4], det1, vis.keypoint_ok[3:4], ep.intrinsics.K, ep.distortion, w, h, thr, cfg, None)
    assert T1 is not None and episode_errors(T1, T_true, panda, one.joints)["add_m"] < 0.01
    assert _frames_start(one, panda, kps, kp3d[3:4], det1, few[3:4], ep.intrinsics.K, ep.distortion, w, h, thr, cfg, None) is None


def test_multi_scale_detection_maps_every_scale_back_to_the_same_image_point(monkeypatch):
    """`detect` with several `scales` runs the network at each input size and decodes the averaged
    heatmaps: a network that puts each keypoint at the same image point at every size gives that
    point back (within 0.15 px) in the original image's pixels, as one scale does; a keypoint the
    scales disagree on (another place at each size) comes back with a lower confidence than one
    they agree on."""
    import types

    import ctrnetx.pipeline.detect as detect_mod
    from ctrnetx.codecs.heatmap import HeatmapCodec

    W, H = 320, 240
    agreed = np.array([[101.3, 57.8], [250.6, 190.2]])  # image px, pixel centres at integers
    codec = HeatmapCodec(4, 8.0)

    def network(x):
        b, _, h, w = x.shape
        uv = (agreed + 0.5) * np.array([w / W, h / H]) - 0.5  # the same image points in input px
        moving = np.array([[40.0 + 0.1 * w, 30.0]])  # an input-px point: another image point at each size
        pts = torch.as_tensor(np.concatenate([uv, moving])[None].repeat(b, 0), dtype=torch.float32)
        hm = codec.encode(pts, torch.ones(b, 3, dtype=torch.bool), codec.heatmap_size(w, h))
        return types.SimpleNamespace(heatmaps=hm, mask_logits=torch.zeros(b, 1, h // 4, w // 4), part_logits=torch.zeros(b, 2))

    monkeypatch.setattr(detect_mod, "inference_model", lambda model: network)
    model = types.SimpleNamespace(cfg=types.SimpleNamespace(stride=4, sigma_px=8.0, input_width=256, input_height=192))
    image = np.zeros((H, W, 3), np.uint8)
    one = detect_mod.detect(model, [image])
    fused = detect_mod.detect(model, [image], scales=(1.0, 1.25, 1.5))
    for det in (one, fused):
        assert np.abs(det.uv[0, :2] - agreed).max() < 0.15, det.uv[0, :2]
        assert det.mask_prob.shape == (1, 48, 64) and det.part_prob.shape == (1, 2)
    assert fused.confidence[0, :2].min() > 0.9
    assert fused.confidence[0, 2] < 0.8 * fused.confidence[0, :2].min()


def test_detect_scales_outside_the_usable_range_are_refused_before_any_work():
    """An empty `detect_scales` or one far outside the training size (a settings file's typo) is
    an `InputError` naming the setting, raised before the episode is read."""
    import types

    from ctrnetx.errors import InputError
    from ctrnetx.pipeline.calibrate import calibrate_and_detections

    for bad in ((), (1.0, 12.0), (0.0,)):
        with pytest.raises(InputError, match="detect_scales"):
            calibrate_and_detections(None, None, types.SimpleNamespace(), CalibrationConfig(detect_scales=bad), progress=False)
